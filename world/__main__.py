import sys

from world.service import main

sys.exit(main())
