"""`python -m worldmodel_audit.cli`, as `wmaudit`."""

import sys

from worldmodel_audit.cli.app import main

if __name__ == "__main__":
    sys.exit(main())
