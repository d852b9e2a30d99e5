"""Live operations on a running swarm.

  python -m deploy.swarmctl --swarm NAME ls          ids and pids of the agents alive
  python -m deploy.swarmctl --swarm NAME add 5       the launcher forks 5 agents with fresh ids
  python -m deploy.swarmctl --swarm NAME kill 17 18  those agents exit (their cells are freed)

`add` asks the launcher that runs the swarm (run_swarm.py); `kill` asks the agent itself, so
it works for agents on any machine. `--connect` defaults to the local run's endpoint file.
"""

from __future__ import annotations

import argparse
import sys

from transport import bus, wire


def alive(node: bus.Node) -> list[tuple[int, int]]:
    """(id, pid) of every agent whose liveliness token is up."""
    out = []
    for reply in node.session.liveliness().get(node.keys.alive_agents(), timeout=3.0):
        if reply.ok is not None and (who := node.keys.agent_of_token(str(reply.ok.key_expr))) is not None:
            out.append(who)
    return sorted(out)


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m deploy.swarmctl", description=__doc__.split("\n\n")[0])
    ap.add_argument("--swarm", default="swarm")
    ap.add_argument("--connect", help="zenoh endpoint (default: the local run's endpoint file)")
    sub = ap.add_subparsers(dest="op", required=True)
    sub.add_parser("ls", help="list the agents alive")
    add = sub.add_parser("add", help="add agents")
    add.add_argument("count", type=int)
    kill = sub.add_parser("kill", help="stop agents by id")
    kill.add_argument("ids", type=int, nargs="+")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    cfg = bus.BusConfig(connect=args.connect, swarm=args.swarm)
    status = []

    def body(node: bus.Node) -> None:
        if args.op == "ls":
            for agent, pid in alive(node):
                print(f"agent {agent} pid {pid}")
        elif args.op == "add":
            replies = node.get(node.keys.add(), wire.AddRequest(count=args.count), wire.Added, timeout=10.0)
            if not replies:
                status.append(f"no launcher of swarm {args.swarm!r} answered")
            for r in replies:
                print("added " + " ".join(map(str, r.ids)))
        else:
            for agent in args.ids:
                killed = node.get(node.keys.kill(agent), wire.Empty(), wire.Killed, timeout=3.0)
                if killed:
                    print(f"killed agent {agent} (pid {killed[0].pid})")
                else:
                    status.append(f"agent {agent}: no answer (not alive?)")

    bus.run_node("tap-ctl", cfg, body)
    for line in status:
        print(line, file=sys.stderr)
    return 1 if status else 0


if __name__ == "__main__":
    sys.exit(main())
