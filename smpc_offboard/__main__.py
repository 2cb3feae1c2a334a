import sys

from smpc_offboard.app.cli import main

sys.exit(main())
