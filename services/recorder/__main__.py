import sys

from services.recorder import cli

sys.exit(cli())
