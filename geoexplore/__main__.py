import sys

from geoexplore.cli.main import main

sys.exit(main())
