import sys

from virtual_agent.service import main

sys.exit(main())
