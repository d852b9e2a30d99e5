"""Live operations on a running swarm.

  python -m deploy.swarmctl --swarm NAME ls          ids and pids of the agents alive
  python -m deploy.swarmctl --swarm NAME ps [--json] every process: role, id, pid, host, state, last seen
  python -m deploy.swarmctl --swarm NAME add 5       the launcher forks 5 agents with fresh ids
  python -m deploy.swarmctl --swarm NAME kill 17 18  those agents exit (their cells are freed)
  python -m deploy.swarmctl --swarm NAME shape 1     the target becomes shape 1 from the next step
  python -m deploy.swarmctl --swarm NAME stop        every process exits (`ctl/stop`), a launcher after its report

`add` and `shape` ask the launcher that runs the swarm (run_swarm.py; `shape` reads SPEC on
the launcher's host, which asks the world: docs/retarget.md); `kill` asks the agent itself, so
it works for agents on any machine; `ps` asks every process (each answers `proc/<name>`
itself, transport.wire.Proc) and lists, as `silent`, agents and services whose liveliness
token is up but that did not answer (frozen, or swamped). `--connect` defaults to the local run's endpoint file.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from pydantic import ValidationError

from transport import bus, cli, wire

PS_TIMEOUT_S = 2.0
NO_ROOM = "no room for them (the grid keeps a cell free; a swarm with credentials admits ids below --max-agents)"
SILENT = {"host": None, "state": "silent", "started": None, "seen": None}  # up, yet it did not answer


def alive(node: bus.Node) -> list[tuple[int, int]]:
    """(id, pid) of every agent whose liveliness token is up."""
    out = []
    for reply in node.session.liveliness().get(node.keys.alive_agents(), timeout=3.0):
        if reply.ok is not None and (who := node.keys.agent_of_token(str(reply.ok.key_expr))) is not None:
            out.append(who)
    return sorted(out)


def services_up(node: bus.Node) -> list[str]:
    """The services whose liveliness token is up (world, pheromone_server, virtual_agent)."""
    replies = node.session.liveliness().get(node.keys.alive_service("*"), timeout=3.0)
    return sorted(str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok is not None)


def processes(node: bus.Node, timeout: float = PS_TIMEOUT_S) -> list[dict]:
    """Every process of the swarm that answers on `proc/*` (this one left out), and every agent
    or service whose token is up but that did not answer (state `silent`: frozen, or swamped),
    sorted by role, then id."""
    own = lambda m: node.keys.proc(m.process)  # noqa: E731
    out = [
        m.model_dump(exclude={"v"})
        for m in node.get(node.keys.proc_all(), wire.Empty(), wire.Proc, timeout, every=True, own=own)
        if not (m.pid == os.getpid() and m.host == bus.HOST)
    ]
    answered = {(p["id"], p["pid"]) for p in out if p["role"] == "agent"}
    for agent, pid in alive(node):
        if (agent, pid) not in answered:
            out.append({"process": f"agent-{agent}", "role": "agent", "id": agent, "pid": pid} | SILENT)
    answering = {p["process"] for p in out}
    for name in services_up(node):
        if name not in answering:
            out.append({"process": name, "role": wire.role_of(name)[0], "id": None, "pid": None} | SILENT)
    rank = {role: i for i, role in enumerate(wire.ROLES)}
    return sorted(
        out, key=lambda p: (rank.get(p["role"], len(rank)), p["id"] if p["id"] is not None else -1, p["pid"] or 0)
    )


def ps_table(procs: list[dict], now: float) -> str:
    """The processes as a table: role, id, pid, host, state, uptime, last seen."""
    rows = [("ROLE", "ID", "PID", "HOST", "STATE", "UP", "LAST SEEN")]
    for p in procs:
        up = f"{now - p['started']:.0f} s" if p["started"] is not None else "-"
        seen = time.strftime("%H:%M:%S", time.localtime(p["seen"])) if p["seen"] is not None else "-"
        rows.append(
            (
                p["role"],
                "" if p["id"] is None else str(p["id"]),
                "-" if p["pid"] is None else str(p["pid"]),
                p["host"] or "?",
                p["state"],
                up,
                seen,
            )
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(r, widths)).rstrip() for r in rows)


def shape_request(spec: str) -> wire.ShapeRequest:
    """An argparse type: the request as it goes on the wire, refused here if it could not go."""
    try:
        return wire.ShapeRequest(spec=spec)
    except ValidationError as exc:
        raise argparse.ArgumentTypeError(f"{exc.errors()[0]['msg']} (got {spec!r})") from None


def parser() -> cli.Parser:
    ap = cli.Parser(prog="python -m deploy.swarmctl", description=__doc__.split("\n\n")[0])
    ap.add_argument("--swarm", default="swarm")
    ap.add_argument("--connect", help="zenoh endpoint (default: the local run's endpoint file)")
    ap.add_argument(
        "--connect-timeout",
        default=bus.CONNECT_TIMEOUT_S,
        help=f"seconds to wait for the router (0: forever; default {bus.CONNECT_TIMEOUT_S:g})",
    )
    ap.add_argument(
        "--credentials",
        help="the swarm's credentials directory, for a tls/ endpoint (default: the local run's, else ~/.sirl/<swarm>)",
    )
    sub = ap.add_subparsers(dest="op", required=True)
    sub.add_parser("ls", help="list the agents alive")
    ps = sub.add_parser("ps", help="list every process of the swarm")
    ps.add_argument("--json", action="store_true", help="a JSON list of objects instead of a table")
    add = sub.add_parser("add", help="add agents")
    add.add_argument("count", type=cli.positive)
    shape = sub.add_parser("shape", help="change the target shape (same grid) from the next step on")
    shape.add_argument(
        "spec",
        type=shape_request,
        help="4 | mnist:<index> | png:PATH | txt:PATH, [@K] [+RxC], read on the launcher's host",
    )
    kill = sub.add_parser("kill", help="stop agents by id")
    kill.add_argument("ids", type=cli.natural, nargs="+")
    sub.add_parser("stop", help="stop every process of the swarm (a run_swarm.py launcher writes its report first)")
    return ap


def main(argv: list[str] | None = None) -> int:
    args = parser().parse_args(argv)
    try:
        cfg = bus.BusConfig(
            connect=args.connect, swarm=args.swarm, connect_timeout=args.connect_timeout, credentials=args.credentials
        )
    except ValidationError as exc:
        cli.fail(cli.validation_line(exc))
    if args.op == "add" and args.count > 1000:  # wire.AddRequest's bound
        cli.fail(f"add: at most 1000 agents at once (got {args.count})")
    status = []

    def body(node: bus.Node) -> None:
        if args.op == "ls":
            for agent, pid in alive(node):
                print(f"agent {agent} pid {pid}")
        elif args.op == "ps":
            procs = processes(node)
            print(json.dumps(procs, indent=1) if args.json else ps_table(procs, time.time()))
            if not procs:
                status.append(f"no process of swarm {args.swarm!r} answered")
        elif args.op == "add":
            replies = node.get(node.keys.add(), wire.AddRequest(count=args.count), wire.Added, timeout=10.0)
            if not replies:
                status.append(f"no launcher of swarm {args.swarm!r} answered")
            for r in replies:
                if r.ids:
                    print("added " + " ".join(map(str, r.ids)))
                if len(r.ids) < args.count:
                    status.append(f"add: {args.count - len(r.ids)} not added: {NO_ROOM}")
        elif args.op == "shape":
            spec = args.spec.spec
            answers = node.get(node.keys.shape(), args.spec, wire.Retargeted, timeout=10.0)
            if not answers:
                status.append(f"no launcher of swarm {args.swarm!r} answered")
            for a in answers:
                if a.error is not None:  # a shape's error names --shape, the launcher's option
                    why = "shape " + a.error.removeprefix("--shape ") if a.error.startswith("--shape ") else a.error
                    status.append(why if spec in why else f"shape {spec}: {why}")
                else:
                    print(f"target {a.shape} ({a.cells} cells) from step {a.step}")
        elif args.op == "stop":
            node.put(node.keys.stop(), wire.Empty())
            print(f"stop sent to swarm {args.swarm!r}")
        else:
            for agent in args.ids:
                killed = node.get(node.keys.kill(agent), wire.Empty(), wire.Killed, timeout=3.0)
                if killed:
                    print(f"killed agent {agent} (pid {killed[0].pid})")
                else:
                    status.append(f"agent {agent}: no answer (not alive?)")

    code = bus.run_node("tap-ctl", cfg, body)
    for line in status:
        print(line, file=sys.stderr)
    return code or (1 if status else 0)


if __name__ == "__main__":
    sys.exit(main())
