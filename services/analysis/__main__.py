import sys

from services.analysis import cli

sys.exit(cli())
