"""``python -m swarm``: the ``swarm`` command line (what the launcher starts its children with)."""

import sys

from swarm.launch.cli import main

sys.exit(main())
