"""fixlab's services: one module per service (a pure core and a thin Zenoh runner), and the CLI."""
