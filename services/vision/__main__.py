import sys

from services.vision import cli

sys.exit(cli())
