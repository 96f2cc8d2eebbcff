import sys

from services.router import cli

sys.exit(cli())
