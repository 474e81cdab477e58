import sys

try:
    from telemetry_tools.cli import main
except KeyboardInterrupt:  # Ctrl-C while Python imports the command line: one line, no traceback
    sys.stderr.write("tt: interrupted\n")
    sys.exit(130)

sys.exit(main())
