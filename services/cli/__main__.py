"""`python -m services.cli ...` (how the lab starts its services, and how the tests run fixlab)."""

import sys

from services.cli import main

sys.exit(main())
