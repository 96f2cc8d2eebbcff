import sys

from services.world import cli

sys.exit(cli())
