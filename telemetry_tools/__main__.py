import sys

from telemetry_tools.cli import main

sys.exit(main())
