import sys

from pheromone_server.process import main

sys.exit(main())
