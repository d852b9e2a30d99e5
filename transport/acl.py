"""The access-control policy of a swarm's routers: zenoh's `access_control` block, by subject
(the common name of the certificate a client presented, transport.credentials).

Everything not allowed here is denied (`default_permission: deny`), on the router, before it
routes anything: a put, a subscription, a query, a reply, a queryable or a liveliness token a
subject may not make is dropped there and reaches nobody. What each may do, on
`sirl/<swarm>/...` (ingress: what it sends the router):

| subject | put | subscribe | query | queryable and reply | liveliness |
|---|---|---|---|---|---|
| `agent-<i>` | `intent/<i>`, `coord/*/*/<i>`, `grad/<i>`, `announce/<i>` | `tick/<i>`, `sense/<i>`, `coord/**`, `event/left`, `weights`, `ctl/stop` | `info`, `weights/latest` | `load/agent-<i>`, `proc/agent-<i>`, `ctl/kill/<i>` | token `alive/agent/<i>/*`; watch `alive/service/*` |
| `world` | `tick`, `tick/*`, `event/*` | `intent/**`, `announce/**`, `ctl/stop` | - | `info`, `ctl/target`, its load/proc | token `alive/service/world`; watch `alive/agent/**`, `alive/service/pheromone_server`, `alive/service/virtual_agent` |
| `pheromone_server` | `sense/*` | `tick`, `ctl/stop` | `info` | its load/proc | token `alive/service/pheromone_server` |
| `virtual_agent` | `weights` | `tick`, `grad/**`, `event/**`, `ctl/stop` | `info` | `weights/latest`, its load/proc | token `alive/service/virtual_agent` |
| `operator` | `ctl/stop` | `tick`, `event/**`, `ctl/stop` | `ctl/**`, `info`, `weights/latest`, `load/*`, `proc/*` | `ctl/add`, `ctl/shape`, the taps' load/proc | watch and ask `alive/**` |
| `observer` | - | `tick`, `event/**`, `ctl/stop` | `info`, `load/*`, `proc/*` | the taps' load/proc | watch and ask `alive/**` |
| `router` | everything (the links between the routers of a swarm's hosts) | | | | |

What the router sends a client (egress) is not filtered further: it only ever carries what
some subject was allowed to send, to a subscription or query that subject was allowed to make.

The policy is static (zenoh reads it once, when the router starts), so it names every agent
id a swarm may use: ids 0 .. max_agents-1 (run_swarm's and deploy.router's `--max-agents`).
An agent with a larger id holds a valid certificate but may do nothing.
"""

from __future__ import annotations

from typing import Any

from transport import wire

ALL_MESSAGES = [
    "put",
    "delete",
    "declare_subscriber",
    "query",
    "declare_queryable",
    "reply",
    "liveliness_token",
    "declare_liveliness_subscriber",
    "liveliness_query",
]
MAX_AGENTS = 1024  # default bound on agent ids (docs: the policy's size against the router's cost)
TAPS = ("tap-launcher", "tap-ctl", "tap-load", "tap-dashboard")  # observers' node names (their load/proc)


def _rule(rid: str, messages: list[str], keys: list[str], flows: tuple[str, ...] = ("ingress",)) -> dict:
    return {"id": rid, "permission": "allow", "flows": list(flows), "messages": messages, "key_exprs": keys}


def _own(base: str, names: list[str]) -> list[str]:
    """The load and proc keys of processes `names` (every node answers both)."""
    return [f"{base}/{kind}/{n}" for n in names for kind in ("load", "proc")]


def agent_rules(keys: wire.Keys, agent: int) -> list[dict]:
    """The rules only agent `agent` has: its own keys."""
    base, a, name = keys.base, str(agent), f"agent-{agent}"
    puts = [keys.intent(agent), keys.coord("*", "*", agent), keys.grad(agent), keys.announce(agent)]
    serve = [*_own(base, [name]), f"{base}/ctl/kill/{a}"]
    return [
        _rule(f"{name}/put", ["put"], puts),
        _rule(f"{name}/sub", ["declare_subscriber"], [keys.agent_tick(agent), keys.sense(agent)]),
        _rule(f"{name}/serve", ["declare_queryable", "reply"], serve),
        _rule(f"{name}/token", ["liveliness_token"], [f"{base}/alive/agent/{a}/*"]),
    ]


def policy(swarm: str, max_agents: int = MAX_AGENTS) -> dict[str, Any]:
    """The `access_control` block of a router of `swarm` that admits agents 0..max_agents-1."""
    keys = wire.Keys(swarm)
    base = keys.base
    watch = ["declare_liveliness_subscriber", "liveliness_query"]
    serve = ["declare_queryable", "reply"]
    sub = ["declare_subscriber"]
    stop = f"{base}/ctl/stop"
    rules = [
        _rule("egress", ALL_MESSAGES, [f"{base}/**"], ("egress",)),
        _rule("router", ALL_MESSAGES, ["**"], ("ingress", "egress")),
        # every agent
        _rule(
            "agents/sub",
            sub,
            [f"{base}/coord/**", f"{base}/event/left", f"{base}/weights", stop],
        ),
        _rule("agents/query", ["query"], [f"{base}/info", f"{base}/weights/latest"]),
        _rule("agents/watch", watch, [f"{base}/alive/service/*"]),
        # world
        _rule("world/put", ["put"], [f"{base}/tick", f"{base}/tick/*", f"{base}/event/*"]),
        _rule("world/sub", sub, [f"{base}/intent/**", f"{base}/announce/**", stop]),
        _rule("world/serve", serve, [keys.info(), keys.target(), *_own(base, ["world"])]),
        _rule(
            "world/watch",
            watch,
            [f"{base}/alive/agent/**", f"{base}/alive/service/pheromone_server", f"{base}/alive/service/virtual_agent"],
        ),
        _rule("world/token", ["liveliness_token"], [f"{base}/alive/service/world"]),
        # pheromone server
        _rule("pheromone_server/put", ["put"], [f"{base}/sense/*"]),
        _rule("pheromone_server/sub", sub, [f"{base}/tick", stop]),
        _rule("pheromone_server/query", ["query"], [f"{base}/info"]),
        _rule("pheromone_server/serve", serve, _own(base, ["pheromone_server"])),
        _rule("pheromone_server/token", ["liveliness_token"], [f"{base}/alive/service/pheromone_server"]),
        # virtual agent
        _rule("virtual_agent/put", ["put"], [f"{base}/weights"]),
        _rule("virtual_agent/sub", sub, [f"{base}/tick", f"{base}/grad/**", f"{base}/event/**", stop]),
        _rule("virtual_agent/query", ["query"], [f"{base}/info"]),
        _rule("virtual_agent/serve", serve, [f"{base}/weights/latest", *_own(base, ["virtual_agent"])]),
        _rule("virtual_agent/token", ["liveliness_token"], [f"{base}/alive/service/virtual_agent"]),
        # observers (read only) and the operator (observer + control)
        _rule("observer/sub", sub, [f"{base}/tick", f"{base}/event/**", stop]),
        _rule("observer/query", ["query"], [f"{base}/info", f"{base}/load/*", f"{base}/proc/*"]),
        _rule("observer/serve", serve, _own(base, list(TAPS))),
        _rule("observer/watch", watch, [f"{base}/alive/**"]),
        _rule("operator/put", ["put"], [stop]),
        _rule("operator/query", ["query"], [f"{base}/ctl/**", f"{base}/weights/latest"]),
        _rule("operator/serve", serve, [keys.add(), keys.shape()]),  # the launcher's, with --connect
    ]
    agents = [f"agent-{i}" for i in range(max_agents)]
    subjects = [{"id": s, "cert_common_names": [s]} for s in ("router", *wire_roles(), *agents)]
    policies = [
        {"id": "router", "rules": ["egress", "router"], "subjects": ["router"]},
        *(
            [{"id": "agents", "rules": ["egress", "agents/sub", "agents/query", "agents/watch"], "subjects": agents}]
            if agents
            else []
        ),
        *(
            {
                "id": role,
                "rules": ["egress", *(r["id"] for r in rules if r["id"].startswith(role + "/"))],
                "subjects": [role],
            }
            for role in ("world", "pheromone_server", "virtual_agent", "observer")
        ),
        {
            "id": "operator",
            "rules": ["egress", *(r["id"] for r in rules if r["id"].startswith(("observer/", "operator/")))],
            "subjects": ["operator"],
        },
    ]
    for i in range(max_agents):
        own = agent_rules(keys, i)
        rules += own
        policies.append({"id": f"agent-{i}", "rules": [r["id"] for r in own], "subjects": [f"agent-{i}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def wire_roles() -> tuple[str, ...]:
    """The subjects of the roles other than the routers and the agents."""
    return ("world", "pheromone_server", "virtual_agent", "operator", "observer")
