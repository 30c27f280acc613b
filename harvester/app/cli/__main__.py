"""``python -m harvester.app.cli``."""

import sys

from harvester.app.cli.main import main

sys.exit(main())
