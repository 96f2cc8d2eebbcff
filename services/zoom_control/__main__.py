import sys

from services.zoom_control import cli

sys.exit(cli())
