import sys

from services.target_robot import cli

sys.exit(cli())
