"""Imported by the launcher's forkserver, last of its preloads: the launcher's module becomes
the forkserver's `__main__`, so that a forked child does not run it again.

multiprocessing prepares every child by running the parent's main module anew (as
`__mp_main__`) unless the child's `__main__` already is that file or module. Python 3.11's
forkserver never receives the main path its `"__main__"` preload needs, so without this each
agent re-ran run_swarm.py after the fork: about 8 MB of private memory per process, copied
on write from the forkserver (docs/scaling.md), for a module no child uses.

It also builds, once, what every agent otherwise builds for itself as it joins
(agent.process.warm): OpenSSL's state alone cost an agent 8.0 ms of CPU and 1,233 page faults
to check its identity, 2.3 ms and 511 with the forkserver's (65 agents, measured in the child).
"""

from __future__ import annotations

import sys

from agent import process as agent_process
from deploy import run_swarm

sys.modules["__main__"] = sys.modules["__mp_main__"] = run_swarm
agent_process.warm()
