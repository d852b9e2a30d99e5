import sys

from pheromone_server.service import main

sys.exit(main())
