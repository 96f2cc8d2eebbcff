import sys

from services.analysis_service import cli

sys.exit(cli())
