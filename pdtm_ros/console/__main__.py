import sys

from pdtm_ros.console.server import main

sys.exit(main())
