import sys

from services.head import cli

sys.exit(cli())
