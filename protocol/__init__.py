"""fixlab's protocol: the Zenoh key space, message types, the codec and service clocks.

Everything that crosses a process boundary is defined here, once. This package imports
nothing else of fixlab.
"""

PROTOCOL_VERSION = 1
