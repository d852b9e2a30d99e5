"""Authentication and authorisation of the distributed backend (transport.credentials,
transport.acl, the tls/ configs of transport.bus): real zenoh sessions and real processes on
127.0.0.1.

The pytest process never opens a zenoh session (a fork after one is open crashes the parent,
tests/test_distributed.py): the router and the sessions that try the policy run in a child
process (`probe`), which prints what got through as JSON. The policy is tried with explicit
key strings, so these tests hold whatever the key helpers of transport.wire look like.
"""

from __future__ import annotations

import json
import os
import stat
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import pytest
from small import SMALL_TEXT as SMALL

from transport import acl, bus, credentials
from transport.credentials import CredentialError, Credentials

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
SWARM = "sec"


@pytest.fixture
def creds(tmp_path) -> Credentials:
    c = Credentials(tmp_path / "creds").make(SWARM)
    for i in (3, 4, 9):
        c.agent(i)
    return c


# ------------------------------------------------------------------ credentials on disk


def test_credentials_are_made_with_private_keys(creds):
    assert stat.S_IMODE(creds.dir.stat().st_mode) == 0o700
    for subject in (credentials.CA, *credentials.ROLES, "agent-3"):
        assert stat.S_IMODE(creds.path(subject, "key").stat().st_mode) == 0o600, subject
        assert creds.path(subject, "crt").exists()
    for subject in (*credentials.ROLES, "agent-3"):
        me = creds.identity(subject)  # CN = subject, issued by the CA, key matches
        assert me.cert == creds.path(subject, "crt")
    assert {"127.0.0.1", "localhost"} <= creds.names("router")
    assert creds.identity_of("agent-3").subject == "agent-3"
    assert creds.identity_of("tap-ctl").subject == "operator"
    assert creds.identity_of("tap-load").subject == "observer"
    assert creds.identity_of("world").subject == "world"


def test_bad_credential_files_are_one_line_errors(creds, tmp_path):
    with pytest.raises(CredentialError, match=r"agent-7\.crt: missing"):
        creds.identity("agent-7")
    creds.path("agent-4", "crt").write_text("garbage\n")
    with pytest.raises(CredentialError, match=r"agent-4\.crt: not a PEM certificate"):
        creds.identity("agent-4")
    creds.path("agent-9", "key").write_bytes(creds.path("agent-3", "key").read_bytes())
    with pytest.raises(CredentialError, match=r"agent-9\.crt: does not match .*agent-9\.key"):
        creds.identity("agent-9")
    other = Credentials(tmp_path / "other").make(SWARM)
    for kind in ("crt", "key"):
        creds.path("world", kind).write_bytes(other.path("world", kind).read_bytes())
    with pytest.raises(CredentialError, match=r"world\.crt: not issued by .*ca\.crt"):
        creds.identity("world")
    with pytest.raises(CredentialError, match="unknown subject"):
        creds.issue("agent-x")


def test_issue_command_mints_an_agent_and_widens_the_router(creds):
    run = lambda *a: subprocess.run(  # noqa: E731
        [PY, "-m", "deploy.credentials", "--swarm", SWARM, "--dir", str(creds.dir), *a],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    out = run("issue", "agent-100", "router", "--san", "10.9.8.7")
    assert out.returncode == 0, out.stderr
    assert creds.identity("agent-100").subject == "agent-100"
    assert {"10.9.8.7", "127.0.0.1"} <= creds.names("router")
    creds.path("agent-100", "key").write_text("broken")
    out = run("export", "--to", str(creds.dir.parent / "hostb"), "agent-100")
    assert out.returncode == 2 and out.stderr.count("\n") == 1 and "agent-100.key" in out.stderr


def test_a_refused_export_or_make_writes_nothing(creds, tmp_path):
    """Export reads and checks every file before it writes the first; what the filesystem
    refuses (a file where the directory would be) is a CredentialError, not an OSError."""
    creds.path("agent-4", "key").write_text("broken")
    with pytest.raises(CredentialError, match=r"agent-4\.key: not an unencrypted PEM private key"):
        creds.export(["world", "agent-4"], tmp_path / "hostb")
    assert not (tmp_path / "hostb").exists()
    with pytest.raises(CredentialError, match="that is the credentials directory itself"):
        creds.export(["world"], creds.dir)
    (tmp_path / "file").write_text("")
    with pytest.raises(CredentialError, match=r"file: not a directory"):
        creds.export(["world"], tmp_path / "file")
    with pytest.raises(CredentialError, match=r"file: not a directory"):
        Credentials(tmp_path / "file").make(SWARM)
    assert (tmp_path / "file").read_text() == ""


# ------------------------------------------------------------------ sessions and the policy


def probe(directory: str, foreign: str, max_agents: int) -> None:
    """In a child process: a router with mutual TLS and the policy, then sessions that try to
    get in and to speak for others. Prints what got through, as JSON."""
    import zenoh

    from transport import bus

    creds, results = Credentials(directory), {}
    ep = f"tls/127.0.0.1:{bus.free_port()}"
    router = zenoh.open(bus.router_config([ep], tls=creds.identity("router"), access=acl.policy(SWARM, max_agents)))
    base = f"sirl/{SWARM}"

    def opens(config) -> bool:
        try:
            zenoh.open(config).close()
            return True
        except zenoh.ZError:
            return False

    def raw(endpoint: str, tls: dict | None) -> zenoh.Config:
        c = {"mode": "client", "connect": {"endpoints": [endpoint], "timeout_ms": 1500}}
        c |= {"scouting": {"multicast": {"enabled": False}}}
        return zenoh.Config.from_json5(json.dumps(c | ({"transport": {"link": {"tls": tls}}} if tls else {})))

    t0 = time.monotonic()
    results["no_certificate"] = opens(raw(ep, {"root_ca_certificate": str(creds.path("ca", "crt"))}))
    results["plain_tcp"] = opens(raw(ep.replace("tls/", "tcp/"), None))
    stranger = Credentials(foreign).identity("agent-3")  # a certificate of another swarm's CA
    results["other_ca"] = opens(bus.client_config(ep, 1.5, stranger))
    try:
        bus.connect(ep, 1.5, stranger)
        results["connect_error"] = ""
    except bus.ConnectError as exc:
        results["connect_error"] = str(exc)
    results["refused_in_s"] = (time.monotonic() - t0) / 4

    t0 = time.monotonic()
    session = {s: bus.connect(ep, 5, creds.identity(s)) for s in ("world", "agent-3", "agent-4", "agent-9", "observer")}
    results["open_s"] = (time.monotonic() - t0) / len(session)
    session["operator"] = bus.connect(ep, 5, creds.identity("operator"))
    heard: dict[str, list[str]] = {"world": [], "agent-4": [], "coord": [], "tokens": [], "services": []}

    def hear(who):
        return lambda s: heard[who].append(
            f"{str(s.key_expr).removeprefix(base + '/')} {s.payload.to_bytes().decode()}"
        )

    w = session["world"]
    subs = [w.declare_subscriber(f"{base}/{k}", hear("world")) for k in ("intent/*", "announce/*")]
    subs.append(session["agent-4"].declare_subscriber(f"{base}/coord/1/1/*", hear("coord")))
    subs += [session["agent-4"].declare_subscriber(f"{base}/{k}", hear("agent-4")) for k in ("tick", "tick/4")]
    subs.append(session["agent-4"].declare_subscriber(f"{base}/sense/4", hear("agent-4")))
    subs.append(
        w.liveliness().declare_subscriber(
            f"{base}/alive/agent/*/*", lambda s: heard["tokens"].append(str(s.key_expr).removeprefix(base + "/"))
        )
    )
    a4 = session["agent-4"]
    subs.append(  # an agent watches the services' tokens: the world's, back, reopens its step window
        a4.liveliness().declare_subscriber(
            f"{base}/alive/service/*", lambda s: heard["services"].append(str(s.key_expr).removeprefix(base + "/"))
        )
    )
    kill4 = a4.declare_queryable(f"{base}/ctl/kill/4", lambda q: q.reply(f"{base}/ctl/kill/4", b"agent-4"))
    info = w.declare_queryable(f"{base}/info", lambda q: q.reply(f"{base}/info", b"world"))
    a3 = session["agent-3"]
    fake_info = a3.declare_queryable(f"{base}/info", lambda q: q.reply(f"{base}/info", b"agent-3"))
    time.sleep(0.5)
    for key in ("intent/3", "intent/4", "coord/1/1/3", "coord/1/1/4", "announce/3", "announce/4"):
        a3.put(f"{base}/{key}", b"agent-3")
    session["agent-9"].put(f"{base}/intent/9", b"agent-9")  # a valid certificate, an id the policy does not admit
    for who in ("observer", "agent-3", "world"):
        session[who].put(f"{base}/tick/4", who.encode())
    w.put(f"{base}/tick", b"world")  # the whole swarm's: not for an agent
    a3.put(f"{base}/sense/4", b"agent-3")
    tokens = [a3.liveliness().declare_token(f"{base}/alive/agent/{i}/{os.getpid()}") for i in (3, 4)]
    tokens.append(a3.liveliness().declare_token(f"{base}/alive/service/world"))
    time.sleep(0.8)
    results["service_tokens_before_the_world"] = list(heard["services"])
    tokens.append(w.liveliness().declare_token(f"{base}/alive/service/world"))
    time.sleep(0.5)
    results["heard"] = heard
    replies = lambda who, key: sorted(  # noqa: E731
        r.ok.payload.to_bytes().decode() for r in session[who].get(f"{base}/{key}", timeout=1.0) if r.ok is not None
    )
    results["kill_4_asked_by"] = {who: replies(who, "ctl/kill/4") for who in ("agent-3", "observer", "operator")}
    results["info_answered_by"] = replies("observer", "info")
    print(json.dumps(results))
    for x in [*subs, kill4, info, fake_info, *tokens]:
        x.undeclare()
    for s in session.values():
        s.close()
    router.close()


@pytest.fixture
def probed(creds, tmp_path) -> dict:
    foreign = Credentials(tmp_path / "foreign").make(SWARM)
    foreign.agent(3)
    out = subprocess.run(
        [
            PY,
            "-c",
            f"import sys; sys.path.insert(0, {str(ROOT / 'tests')!r}); "
            f"from test_security import probe; probe({str(creds.dir)!r}, {str(foreign.dir)!r}, 8)",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_a_client_without_this_swarms_certificate_cannot_open_a_session(probed):
    assert probed["no_certificate"] is False
    assert probed["plain_tcp"] is False
    assert probed["other_ca"] is False
    assert "refused these credentials" in probed["connect_error"]


def test_each_agent_speaks_only_for_itself(probed):
    world = set(probed["heard"]["world"])
    assert {"intent/3 agent-3", "announce/3 agent-3"} <= world
    assert not {"intent/4 agent-3", "announce/4 agent-3"} & world
    assert probed["heard"]["coord"] == ["coord/1/1/3 agent-3"]  # its neighbour hears it, not as agent 4
    assert "intent/9 agent-9" not in world  # beyond --max-agents: nothing
    assert [t.split("/")[2] for t in probed["heard"]["tokens"]] == ["3"]  # no token for agent 4
    assert probed["service_tokens_before_the_world"] == []  # agent 3 cannot pass for the world
    assert probed["heard"]["services"] == ["alive/service/world"]  # the world's own token is seen


def test_only_the_world_ticks_and_only_the_operator_controls(probed):
    agent4 = probed["heard"]["agent-4"]
    assert agent4 == ["tick/4 world"]  # neither the observer's tick nor agent 3's, nor its sense/4, nor the swarm's
    assert probed["kill_4_asked_by"] == {"agent-3": [], "observer": [], "operator": ["agent-4"]}
    assert probed["info_answered_by"] == ["world"]  # agent 3's queryable on info was refused


def test_the_policy_covers_the_ids_it_is_made_for():
    block = acl.policy("lab", 5)
    assert block["default_permission"] == "deny"
    agents = [s["id"] for s in block["subjects"] if s["id"].startswith("agent-")]
    assert agents == [f"agent-{i}" for i in range(5)]
    own = {r["id"]: r for r in block["rules"]}
    assert own["agent-2/put"]["key_exprs"] == [
        "sirl/lab/intent/2",
        "sirl/lab/coord/*/*/2",
        "sirl/lab/grad/2",
        "sirl/lab/announce/2",
    ]
    assert own["agent-2/token"]["key_exprs"] == ["sirl/lab/alive/agent/2/*"]


# ------------------------------------------------------------------ real processes


def run_swarm(tmp: Path, name: str, *extra: str, timeout: float = 180) -> subprocess.CompletedProcess:
    return subprocess.run(
        [PY, str(ROOT / "deploy/run_swarm.py"), "--swarm", name, "--shape", f"txt:{tmp / 'small.txt'}"]
        + ["--steps", "40", "--seed", "3", "--method", "dc", "--quiet", "--record", *extra],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        start_new_session=True,
    )


def test_a_swarm_with_credentials_runs_as_one_without(tmp_path):
    (tmp_path / "small.txt").write_text(SMALL)
    name = f"s{uuid.uuid4().hex[:8]}"
    where = tmp_path / "creds"
    secure = run_swarm(tmp_path, name, "--credentials", str(where), "--report", str(tmp_path / "tls.json"))
    assert secure.returncode == 0, secure.stderr[-3000:]
    plain = run_swarm(tmp_path, name, "--insecure", "--report", str(tmp_path / "tcp.json"))
    assert plain.returncode == 0, plain.stderr[-3000:]
    tls, tcp = (json.loads((tmp_path / f).read_text()) for f in ("tls.json", "tcp.json"))
    assert tls["endpoint"].startswith("tls/") and tcp["endpoint"].startswith("tcp/")
    assert tls["positions"] == tcp["positions"] and tls["total_moves"] == tcp["total_moves"]
    assert tls["message_load"]["processes"] == tcp["message_load"]["processes"]  # everyone answered its load
    made = Credentials(where)
    assert all(made.identity(f"agent-{i}") for i in range(18))  # minted as they were started


def test_a_member_without_credentials_is_refused_by_a_running_swarm(tmp_path):
    (tmp_path / "small.txt").write_text(SMALL)
    name = f"s{uuid.uuid4().hex[:8]}"
    swarm = subprocess.Popen(
        [PY, str(ROOT / "deploy/run_swarm.py"), "--swarm", name, "--shape", f"txt:{tmp_path / 'small.txt'}"]
        + ["--steps", "100000", "--method", "dc", "--quiet", "--credentials", str(tmp_path / "creds")]
        + ["--report", str(tmp_path / "r.json")],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    try:
        endpoint_file = bus.endpoint_file(name)
        deadline = time.monotonic() + 60
        while not endpoint_file.exists():
            assert swarm.poll() is None and time.monotonic() < deadline
            time.sleep(0.2)
        endpoint = endpoint_file.read_text().split()[0]
        assert endpoint.startswith("tls/")
        foreign = Credentials(tmp_path / "foreign").make(name)
        foreign.agent(50)
        cmd = lambda *a: subprocess.run(  # noqa: E731
            [PY, *a], cwd=ROOT, capture_output=True, text=True, timeout=60
        )
        out = cmd("-m", "agent", "--connect", endpoint, "--swarm", name, "--id", "50", "--method", "dc")
        assert out.returncode == 2 and f".sirl/{name}/ca.crt: missing" in out.stderr, out.stderr  # none of its own
        out = cmd("-m", "agent", "--connect", endpoint, "--swarm", name, "--id", "50", "--method", "dc",
                  "--credentials", str(foreign.dir), "--connect-timeout", "2")  # fmt: skip
        assert out.returncode == 2 and "refused these credentials" in out.stderr, out.stderr
        out = cmd("-m", "deploy.swarmctl", "--swarm", name, "--credentials", str(tmp_path / "none"), "ls")
        assert out.returncode == 2 and out.stderr.startswith("error: credentials: ") and "none/ca.crt" in out.stderr
        out = cmd("-m", "deploy.swarmctl", "--swarm", name, "ps")  # the run's own credentials, from its endpoint file
        assert out.returncode == 0 and "world" in out.stdout, out.stderr
    finally:
        os.killpg(swarm.pid, 9)
        swarm.wait(10)


@pytest.mark.parametrize(
    "extra, says",
    [
        (["--insecure", "--listen", "tcp/10.1.2.3:7447"], "--insecure: --listen tcp/10.1.2.3:7447 is not"),
        (["--listen", "tcp/10.1.2.3:7447"], "with credentials the router listens on tls/"),
    ],
)
def test_no_open_router_beyond_loopback(tmp_path, extra, says):
    (tmp_path / "small.txt").write_text(SMALL)
    out = run_swarm(tmp_path, f"s{uuid.uuid4().hex[:8]}", "--credentials", str(tmp_path / "c"), *extra, timeout=60)
    assert out.returncode == 2 and says in out.stderr, out.stderr


def test_a_tap_takes_the_credentials_of_the_live_run_on_its_endpoint(tmp_path, monkeypatch):
    """A killed launcher's endpoint file may name the endpoint of a live run (its port given
    out again): a tap took the first file's credentials, by then deleted (a flaky test)."""
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    live = Credentials(tmp_path / "live").make("b", ["127.0.0.1"])
    bus.write_endpoint("b", "tls/127.0.0.1:7447", live.dir)
    (bus.endpoint_dir() / "a.endpoint").write_text(f"tls/127.0.0.1:7447\n{dead_pid()}\n{tmp_path / 'gone'}\n")
    assert bus.local_identity("tls/127.0.0.1:7447").ca == live.identity_of("tap-ctl").ca
    (bus.endpoint_dir() / "b.endpoint").unlink()
    with pytest.raises(bus.ConnectError, match="needs credentials"):
        bus.local_identity("tls/127.0.0.1:7447")


def dead_pid() -> int:
    """The pid of a process that has ended (and been reaped)."""
    proc = subprocess.Popen(["true"])
    proc.wait()
    return proc.pid


def test_an_endpoint_directory_of_another_user_or_that_others_may_write_is_refused(tmp_path, monkeypatch):
    """Endpoint files name the router and the credentials directory swarmctl, the load tap and
    the dashboard use: the shared /tmp/sirl let any local user plant one (or a symlink the
    launcher wrote through). Each user has a 0700 directory of their own, checked."""
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    where = bus.endpoint_dir()
    assert where == tmp_path / f"sirl-{os.getuid()}" and stat.S_IMODE(where.stat().st_mode) == 0o700
    bus.write_endpoint("s", "tcp/127.0.0.1:7447")
    assert bus.read_endpoint("s") == "tcp/127.0.0.1:7447"
    where.chmod(0o777)
    with pytest.raises(bus.ConnectError, match="not this user's own directory .* mode 0o777"):
        bus.read_endpoint("s")
    where.chmod(0o700)
    if os.getuid() == 0:
        os.chown(where, 4242, -1)
        with pytest.raises(bus.ConnectError, match="uid 4242"):
            bus.endpoint_file("s")
        os.chown(where, 0, -1)
    (where / "s.endpoint").unlink()
    (where / "s.endpoint").symlink_to(tmp_path / "victim")
    with pytest.raises(OSError):  # never written through a link
        bus.write_endpoint("s", "tcp/127.0.0.1:7447")
    assert not (tmp_path / "victim").exists()
