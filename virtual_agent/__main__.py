import sys

from virtual_agent.process import main

sys.exit(main())
