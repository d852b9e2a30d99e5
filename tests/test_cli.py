"""Every command line, run as a user would (real processes, a real router on 127.0.0.1):

- a bad command line is refused with exactly one line on stderr, `error: ...`, exit code 2,
  before anything starts (no usage block, no traceback, no wrapping at 80 columns, no stray
  endpoint file);
- `--connect` to an endpoint where no router listens ends with one such line within the
  connect timeout, and Ctrl-C while it waits ends the process within 3 s;
- every process of a swarm has its title (`sirl-<role>`) and `swarmctl ps` lists them all.

The pytest process never opens a zenoh session (test_distributed's rule).
"""

from __future__ import annotations

import json
import os
import random
import re
import signal
import socket
import subprocess
import time
import uuid
from pathlib import Path

import pytest
from test_distributed import PY, ROOT, Swarm

from deploy.run_swarm import sigint_deferred
from transport.bus import endpoint_file, free_port

ENV = {**os.environ, "COLUMNS": "40"}  # a line rich wrapped would show as several
SWARM = f"t{uuid.uuid4().hex[:8]}"  # a swarm nobody runs
RUN = ["deploy/run_swarm.py", "--quiet"]

# name -> (argv after `python`, the start of the one line on stderr); {tmp}: a scratch folder
# holding bad.pt, 300 seeded random bytes
REFUSED = {
    "run_swarm steps": (RUN + ["--steps", "-5"], "error: --steps: Input should be greater than or equal to 1 (got -5)"),
    "run_swarm swarm": (RUN + ["--swarm", f"{SWARM}/x"], f"error: --swarm: swarm name '{SWARM}/x': must be"),
    "run_swarm checkpoint": (  # not --quiet: the error still goes to stderr
        ["deploy/run_swarm.py", "--checkpoint", "{tmp}/bad.pt"],
        "error: checkpoint {tmp}/bad.pt: not a readable torch checkpoint (UnpicklingError: ",
    ),
    "run_swarm connect": (RUN + ["--connect", "garbage"], "error: --connect: a zenoh endpoint is <protocol>/"),
    "run_swarm checkpoint of a hand-set method": (
        RUN + ["--method", "dc", "--checkpoint", "{tmp}/bad.pt"],
        "error: --method dc: a hand-set method takes no --checkpoint",
    ),
    "run_swarm option": (RUN + ["--bogus", "1"], "error: unrecognized arguments: --bogus 1"),
    "run_swarm agents": (RUN + ["--agents", "5000"], "error: --agents 5000: the 28x28 grid of shape"),
    "run_swarm no free cell": (
        RUN + ["--agents", "784"],
        "error: --agents 784: the 28x28 grid of shape 4 has 784 cells, and a swarm needs a free one",
    ),
    "run_swarm report dir": (RUN + ["--report", "{tmp}"], "error: --report {tmp}: names a directory, not a file"),
    "run_swarm report under a file": (
        RUN + ["--report", "{tmp}/bad.pt/r.json"],
        "error: --report {tmp}/bad.pt/r.json: {tmp}/bad.pt is a file, not a directory",
    ),
    "run_swarm report unwritable": (  # found before the run, not after it
        RUN + ["--report", "/proc/r.json"],
        "error: --report /proc/r.json: cannot write (No such file or directory)",
    ),
    "run_swarm samples not a sample set": (
        RUN + ["--train", "--samples", "{tmp}/bad.pt"],
        "error: sample set {tmp}/bad.pt: not an .npz file (python -m deploy.samples makes one)",
    ),
    "evaluate plot a file": (
        ["-m", "deploy.evaluate", "--method", "dc", "--plot", "{tmp}/bad.pt"],
        "error: --plot {tmp}/bad.pt: {tmp}/bad.pt is a file, not a directory",
    ),
    "run_swarm remote": (
        RUN + ["--shape", "1", "--remote", "3,65"],
        "error: --remote 3,65: the swarm starts with agents 0..64, not 65",
    ),
    "run_swarm seed": (RUN + ["--seed", str(2**32)], "error: --seed: Input should be less than or equal to 4294967295"),
    "evaluate seed": (
        ["-m", "deploy.evaluate", "--method", "dc", "--seed", str(2**70)],
        "error: argument --seed: must be <= 4294967295",
    ),
    "evaluate steps": (
        ["-m", "deploy.evaluate", "--method", "dc", "--steps", str(10**12)],
        "error: argument --steps: must be <= 1000000",
    ),
    "run_swarm memory": (  # 224x224 cells hold them; no machine here has 488 GiB to spare
        RUN + ["--shape", "4@8", "--agents", "50000"],
        "error: --agents 50000: their processes need about 488.3 GiB (10 MB each), and ",
    ),
    "run_swarm method": (RUN + ["--method", "cs"], "error: --method cs: needs more than one agent"),
    "evaluate runs": (["-m", "deploy.evaluate", "--method", "dc", "--runs", "0"], "error: argument --runs: must be"),
    "evaluate seeds": (  # it ran seed 2**32 as the second run, a seed --seed itself refuses
        ["-m", "deploy.evaluate", "--method", "dc", "--seed", "4294967295", "--runs", "2"],
        "error: --seed 4294967295 --runs 2: run i plays seed + i, and 4294967296 is past the largest seed",
    ),
    "evaluate method": (["-m", "deploy.evaluate", "--method", "nope"], "error: --method 'nope': unknown"),
    "train gamma2": (
        ["-m", "deploy.train", "--out", "{tmp}/t", "--gamma2", "5"],
        "error: --gamma2: Input should be less than or equal to 1 (got 5.0)",
    ),
    "samples runs": (["-m", "deploy.samples", "--runs", "0"], "error: argument --runs: must be >= 1 (got 0)"),
    "swarmctl swarm": (["-m", "deploy.swarmctl", "--swarm", "a/b", "ls"], "error: --swarm: swarm name 'a/b'"),
    "credentials swarm": (  # its directory would be ~/.sirl/.. : the user's home
        ["-m", "deploy.credentials", "--swarm", "..", "make"],
        "error: --swarm: swarm name '..': must be non-empty, not . or ..",
    ),
    "swarmctl add": (["-m", "deploy.swarmctl", "add", "0"], "error: argument count: must be >= 1 (got 0)"),
    "swarmctl shape": (
        ["-m", "deploy.swarmctl", "shape", ""],
        "error: argument spec: String should have at least 1 character (got '')",
    ),
    "swarmctl no swarm": (["-m", "deploy.swarmctl", "--swarm", SWARM, "ps"], f"error: swarm '{SWARM}': no --connect"),
    "load interval": (["-m", "deploy.load", "--interval", "0"], "error: --interval: Input should be greater than 0"),
    "router listen": (["-m", "deploy.router", "--listen", "garbage"], "error: --listen: a zenoh endpoint is"),
    "router swarm": (  # it enforced swarm 'swarm''s policy
        ["-m", "deploy.router", "--listen", "tls/127.0.0.1:7447"],
        "error: a tls/ router: give --swarm NAME",
    ),
    "run_swarm listen port": (  # zenoh's refusal was a traceback
        [
            "deploy/run_swarm.py",
            "--swarm",
            SWARM,
            "--shape",
            "1",
            "--listen",
            "tls/127.0.0.1",
            "--credentials",
            "{tmp}/c",
        ],
        "error: --listen tls/127.0.0.1: invalid socket address",
    ),
    "world shape": (["-m", "world", "--shape", "99"], "error: --shape '99': expected a paper digit"),
    "agent id": (["-m", "agent", "--id", "-1"], "error: --id: Input should be greater than or equal to 0 (got -1)"),
    "agent id beyond a tick's": (  # int32 ids: a larger one broke every tick it was placed on
        ["-m", "agent", "--id", str(2**31)],
        "error: --id: Input should be less than or equal to 2147483647 (got 2147483648)",
    ),
    "credentials agent id": (
        ["-m", "deploy.credentials", "--dir", "{tmp}/creds", "issue", f"agent-{2**31}"],
        f"error: unknown subject 'agent-{2**31}': one of router, ",
    ),
    "agent method": (["-m", "agent", "--id", "1", "--method", "cs"], "error: --method cs: needs more than one agent"),
    "pheromone_server swarm": (["-m", "pheromone_server", "--swarm", ""], "error: --swarm: swarm name ''"),
    "virtual_agent checkpoint": (
        ["-m", "virtual_agent", "--checkpoint", "{tmp}/bad.pt"],
        "error: checkpoint {tmp}/bad.pt: not a readable torch checkpoint",
    ),
}


def start(argv: list[str]) -> subprocess.Popen:
    return subprocess.Popen(
        [PY, *argv],
        cwd=ROOT,
        env=ENV,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


@pytest.fixture(scope="module")
def refused(tmp_path_factory) -> dict[str, tuple[str, subprocess.CompletedProcess]]:
    """Every case at once (most import torch: one after another they take a minute)."""
    tmp = tmp_path_factory.mktemp("cli")
    (tmp / "bad.pt").write_bytes(random.Random(0).randbytes(300))  # the same bytes, the same error, every run
    return run_side_by_side(REFUSED, tmp)


def run_side_by_side(
    cases: dict[str, tuple[list[str], str]], tmp: Path
) -> dict[str, tuple[str, subprocess.CompletedProcess]]:
    """Every case's command at once, `{tmp}` filled in: name -> (its expected line, what it did)."""
    procs = {name: start([a.format(tmp=tmp) for a in argv]) for name, (argv, _) in cases.items()}
    out = {}
    for name, p in procs.items():
        stdout, stderr = p.communicate(timeout=120)
        out[name] = (cases[name][1].format(tmp=tmp), subprocess.CompletedProcess(p.args, p.returncode, stdout, stderr))
    return out


@pytest.mark.parametrize("name", list(REFUSED))
def test_a_bad_command_line_is_one_error_line(refused, name):
    expected, done = refused[name]
    assert done.returncode == 2, (done.returncode, done.stderr)
    lines = done.stderr.splitlines()
    assert len(lines) == 1 and lines[0].startswith(expected), done.stderr
    assert done.stdout == ""


def test_a_bad_swarm_name_leaves_no_endpoint_file(refused):
    assert refused["run_swarm swarm"][1].returncode == 2
    assert not endpoint_file(SWARM).parent.joinpath(SWARM).exists()
    assert not endpoint_file(SWARM).exists()


def test_a_dashboard_port_in_use_is_refused_before_anything_starts():
    """Before: the launcher printed a URL (its secret) of whoever held the port, and ran on."""
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        done = subprocess.run(
            [PY, *RUN, "--shape", "1", "--steps", "3", "--dashboard", str(port)],
            cwd=ROOT,
            env=ENV,
            capture_output=True,
            text=True,
            timeout=60,
        )
    assert (done.returncode, done.stderr, done.stdout) == (
        2,
        f"error: --dashboard {port}: Address already in use\n",
        "",
    )


def test_a_dashboard_port_left_in_time_wait_is_taken():
    """A run with a page open leaves the page's connections in TIME_WAIT on the dashboard's
    side: the next run on that port was refused as "Address already in use" for a minute."""
    from deploy import dashboard

    server = dashboard.bind(0)
    server.listen()
    port = server.getsockname()[1]
    client = socket.create_connection(("127.0.0.1", port))
    conn, _ = server.accept()
    conn.close()  # the server's end closes first: it waits in TIME_WAIT
    client.close()
    server.close()
    dashboard.bind(port).close()


@pytest.fixture
def memory_cgroup():
    """A memory cgroup of 1 GiB (v1 where its hierarchy is mounted, as here, else v2), removed
    after; skipped where none can be made."""
    name = f"sirl-test-{uuid.uuid4().hex[:8]}"
    v1, v2 = Path("/sys/fs/cgroup/memory"), Path("/sys/fs/cgroup")
    if v1.is_dir():
        where, limit = v1 / name, "memory.limit_in_bytes"
    elif (v2 / "cgroup.subtree_control").exists() and "memory" in (v2 / "cgroup.subtree_control").read_text().split():
        where, limit = v2 / name, "memory.max"
    else:
        pytest.skip("no memory cgroup controller here")
    try:
        where.mkdir()
        (where / limit).write_text(str(2**30))
    except OSError as exc:
        pytest.skip(f"no memory cgroup to make here ({exc})")
    yield where
    for _ in range(50):  # the processes it held are gone; the kernel lets go of it shortly after
        try:
            where.rmdir()
            return
        except OSError:
            time.sleep(0.1)


def test_a_swarm_its_cgroup_cannot_hold_is_refused_before_anything_starts(memory_cgroup, tmp_path):
    """The launcher reads its cgroup's limit, not only the machine's memory: 150 agents need more
    than 1 GiB, 8 do not (they run)."""

    def launch(agents: int) -> subprocess.CompletedProcess:
        cmd = f"echo $$ > {memory_cgroup}/cgroup.procs && exec {PY} {' '.join(RUN)} --insecure --method dc"
        cmd += f" --shape 1 --agents {agents} --steps 2 --swarm {SWARM}m{agents} --report {tmp_path}/run.json"
        return subprocess.run(["sh", "-c", cmd], cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=120)

    big = launch(150)
    assert big.returncode == 2, big.stderr
    said = re.fullmatch(
        r"error: --agents 150: their processes need about 1\.5 GiB \(10 MB each\), and ([0-9.]+) GiB is available here\n",
        big.stderr,
    )
    assert said and float(said[1]) <= 1.0, big.stderr  # the cgroup's 1 GiB, less what the launcher holds
    small = launch(8)
    assert small.returncode == 0, small.stderr
    assert json.loads((tmp_path / "run.json").read_text())["final_agents"] == 8


# ------------------------------------------------------------ --connect where nobody listens


def nobody() -> str:
    """An endpoint on 127.0.0.1 where no router listens (a port free a moment ago)."""
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.mark.parametrize(
    "argv, title, timeout",
    [
        (["-m", "deploy.swarmctl", "--connect", "{ep}", "ls"], "sirl-tap-ctl", 10),  # the default
        (["-m", "deploy.load", "--connect", "{ep}", "--connect-timeout", "2"], "sirl-tap-load", 2),
        (["-m", "agent", "--connect", "{ep}", "--id", "3", "--connect-timeout", "2"], "sirl-agent-3", 2),
        (RUN + ["--connect", "{ep}", "--method", "dc", "--connect-timeout", "2"], "sirl-launcher", 2),
    ],
    ids=["swarmctl", "load", "agent", "run_swarm"],
)
def test_connect_to_nobody_fails_within_the_timeout(argv, title, timeout):
    ep = nobody()
    p = start([a.format(ep=ep) for a in argv])
    titled(p.pid, title)  # imports done (torch takes seconds on a busy machine): it is about to connect
    t0 = time.monotonic()
    _, stderr = p.communicate(timeout=timeout + 30)
    waited = time.monotonic() - t0
    assert p.returncode == 2, stderr
    assert stderr.splitlines() == [f"error: no zenoh router at {ep} within {timeout} s"]
    assert timeout - 0.5 <= waited < timeout + 4  # (run_swarm: its checks of shape and method too)


def titled(pid: int, title: str, timeout: float = 30.0) -> None:
    """Wait until process `pid` carries `title` (bus.set_title: it is about to connect)."""
    deadline = time.monotonic() + timeout
    while Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0].decode() != title:
        assert time.monotonic() < deadline, Path(f"/proc/{pid}/cmdline").read_bytes()
        time.sleep(0.05)


@pytest.mark.parametrize(
    "argv, title, settle",
    [
        (["-m", "deploy.swarmctl", "--connect", "{ep}", "ps"], "sirl-tap-ctl", 0.5),
        (["-m", "world", "--connect", "{ep}", "--connect-timeout", "0"], "sirl-world", 0.5),  # 0: forever
        (RUN + ["--connect", "{ep}", "--method", "dc"], "sirl-launcher", 2.0),  # its checks come first
    ],
    ids=["swarmctl", "world", "run_swarm"],
)
def test_ctrl_c_while_waiting_for_the_router(argv, title, settle):
    p = start([a.format(ep=nobody()) for a in argv])
    try:
        titled(p.pid, title)
        time.sleep(settle)
        assert p.poll() is None  # still waiting
        t0 = time.monotonic()
        p.send_signal(signal.SIGINT)
        _, stderr = p.communicate(timeout=3)
        assert time.monotonic() - t0 < 3
        assert p.returncode == 130 and "Traceback" not in stderr, stderr
    finally:
        if p.poll() is None:
            p.kill()
            p.communicate()


# ------------------------------------------------------------ every process visible


@pytest.fixture
def running(tmp_path):
    s = Swarm(tmp_path, 100000, every=10)
    yield s
    s.kill_all()


def cmdline(pid: int) -> str:
    return Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")[0].decode()


def test_ps_lists_every_process_by_role(running):
    s = running
    s.wait_step(5)
    procs = json.loads(s.ctl("ps", "--json"))
    roles = [p["role"] for p in procs]
    assert roles == ["world", "pheromone_server", "virtual_agent"] + ["agent"] * 18 + ["launcher"]
    agents = [p for p in procs if p["role"] == "agent"]
    assert [p["id"] for p in agents] == list(range(18))  # sorted by role, then id
    assert len({p["pid"] for p in procs}) == len(procs) == 22
    assert next(p for p in procs if p["role"] == "launcher")["pid"] == s.proc.pid
    now = time.time()
    for p in procs:
        assert p["state"] == "running" and p["host"] == socket.gethostname()
        assert p["started"] <= p["seen"] <= now + 1
        title = f"sirl-agent-{p['id']}" if p["role"] == "agent" else f"sirl-{p['role']}"
        assert cmdline(p["pid"]) == title  # the pid exists, and ps and top show the title
    table = s.ctl("ps").splitlines()
    assert table[0].split() == ["ROLE", "ID", "PID", "HOST", "STATE", "UP", "LAST", "SEEN"]
    assert [row.split()[0] for row in table[1:]] == roles
    # a frozen agent keeps its liveliness token but cannot answer: listed as silent
    frozen = agents[4]["pid"]
    os.kill(frozen, signal.SIGSTOP)
    try:
        again = {p["pid"]: p for p in json.loads(s.ctl("ps", "--json"))}
        assert again[frozen]["state"] == "silent" and again[frozen]["id"] == 4
        assert sum(p["state"] == "running" for p in again.values()) == 21
    finally:
        os.kill(frozen, signal.SIGCONT)


def test_the_live_display_ends_its_last_frame_where_the_output_is_not_a_terminal(tmp_path):
    """The README's command, its output piped: the summary starts a line of its own."""
    out = subprocess.run(
        [PY, "deploy/run_swarm.py", "--shape", "1", "--steps", "2", "--insecure", "--report", str(tmp_path / "r.json")],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    final = [i for i, line in enumerate(lines) if line.startswith("final SI ")]
    assert final and lines[final[0] - 1].startswith("step 2/2 "), lines[-4:]


def test_a_garbled_endpoint_file_is_named_not_taken_for_a_connect_option():
    name = f"t{uuid.uuid4().hex[:8]}"
    path = endpoint_file(name)
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        for text, why in (("garbage\n1\n", "a zenoh endpoint is"), ("tcp/127.0.0.1:9\nxx\n", "invalid literal")):
            path.write_text(text)
            out = subprocess.run(
                [PY, "-m", "deploy.swarmctl", "--swarm", name, "ps"],
                cwd=ROOT,
                capture_output=True,
                text=True,
                timeout=60,
            )
            assert out.returncode == 2 and out.stderr.count("\n") == 1, out.stderr
            assert out.stderr.startswith(
                f"error: swarm '{name}': {path} is not an endpoint file of run_swarm.py ({why}"
            )
    finally:
        path.unlink(missing_ok=True)


def test_a_second_launcher_of_a_running_swarm_is_refused_and_leaves_its_endpoint_alone(running):
    s = running
    s.wait_step(1)
    before = endpoint_file(s.name).read_text()
    out = subprocess.run(
        [PY, "deploy/run_swarm.py", "--swarm", s.name, "--steps", "5", "--quiet", "--insecure"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2 and out.stderr.count("\n") == 1, out.stderr
    assert out.stderr.startswith(f"error: --swarm {s.name}: already running on this host (launcher pid {s.proc.pid})")
    assert endpoint_file(s.name).read_text() == before
    assert s.agents()  # the first one still answers swarmctl


@pytest.mark.parametrize("after_s", [0.8, 1.6, 2.4])
def test_ctrl_c_during_start_up_ends_every_process_without_a_traceback(tmp_path, after_s):
    """Ctrl-C (SIGINT to the terminal's process group) while the launcher imports, forks its
    forkserver or starts its children: exit code 130, no traceback, nothing left."""
    proc = subprocess.Popen(
        [PY, "deploy/run_swarm.py", "--shape", "1", "--steps", "50", "--quiet", "--insecure"]
        + ["--swarm", f"t{uuid.uuid4().hex[:8]}", "--report", str(tmp_path / "r.json")],
        cwd=ROOT,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )
    time.sleep(after_s)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and "Traceback" not in err, err
    deadline = time.monotonic() + 10
    while True:
        try:
            os.killpg(proc.pid, 0)
        except ProcessLookupError:
            break
        assert time.monotonic() < deadline, "processes of the swarm outlived its launcher"
        time.sleep(0.1)


def test_a_ctrl_c_during_a_fork_request_comes_once_it_is_sent():
    """run_swarm.sigint_deferred: a SIGINT inside the block (a fork request being sent to the
    forkserver) is raised as KeyboardInterrupt once the block ends, not in the middle of it."""
    done = []
    with pytest.raises(KeyboardInterrupt):
        with sigint_deferred():
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.05)  # the handler has run by now
            done.append(True)
    assert done == [True] and signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_a_router_that_does_not_stop_is_killed_and_its_supervisor_ends():
    """SIGTERM to deploy.router stops its router child; one that is not gone within STOP_S
    (here: frozen) is killed. Before, the supervisor returned and then waited for it for good
    at exit (multiprocessing joins its children), and the port stayed taken."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    supervisor = subprocess.Popen(
        [PY, "-m", "deploy.router", "--listen", endpoint], cwd=ROOT, stdout=subprocess.PIPE, text=True
    )
    try:
        assert supervisor.stdout is not None and "router listening on" in supervisor.stdout.readline()
        children = Path(f"/proc/{supervisor.pid}/task/{supervisor.pid}/children").read_text().split()
        assert len(children) == 1, children
        router = int(children[0])
        os.kill(router, signal.SIGSTOP)  # a router that cannot act on its SIGTERM
        supervisor.send_signal(signal.SIGTERM)
        assert supervisor.wait(15) == 0
        deadline = time.monotonic() + 5
        while Path(f"/proc/{router}").exists() and "Z" not in Path(f"/proc/{router}/stat").read_text().split()[2]:
            assert time.monotonic() < deadline, "the router outlived its supervisor"
            time.sleep(0.1)
    finally:
        supervisor.kill()
        supervisor.wait(5)


def test_a_router_takes_its_swarm_from_its_credentials(tmp_path, capsys):
    """deploy.router enforced the policy of swarm 'swarm' when --swarm was left out, whatever
    the credentials: another swarm's agents never joined through it, and nothing said why."""
    from deploy import router
    from transport import credentials

    where = str(credentials.Credentials(tmp_path / "lab").make("lab").dir)
    listen = "tls/127.0.0.1:7447"

    def policy_of(**given) -> dict:
        _, access = router.security(router.RouterConfig(listen=listen, **given))
        assert access is not None
        return access

    def swarms(access: dict) -> set[str]:
        return {k.split("/")[1] for r in access["rules"] for k in r["key_exprs"] if k.startswith("sirl/")}

    assert swarms(policy_of(credentials=where)) == {"lab"}
    assert capsys.readouterr().err == ""
    assert swarms(policy_of(credentials=where, swarm="lab2")) == {"lab2"}  # a CA reused, as run_swarm allows
    assert capsys.readouterr().err == f"warning: --swarm lab2: {where} was made for swarm 'lab'\n"
    with pytest.raises(SystemExit) as refused:
        router.security(router.RouterConfig(listen=listen))
    assert refused.value.code == 2
    assert "give --swarm NAME" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv",
    [
        ["-m", "deploy.evaluate", "--method", "dc", "--shape", "4", "--runs", "64", "--steps", "20000"],
        ["-m", "deploy.samples", "--out", "{tmp}/s.npz", "--runs", "2000"],
    ],
    ids=["evaluate", "samples"],
)
def test_ctrl_c_of_a_long_command_is_one_line_and_130(tmp_path, argv):
    """Both printed a KeyboardInterrupt traceback (deploy.train and run_swarm.py did not)."""
    proc = start([a.format(tmp=tmp_path) for a in argv])
    time.sleep(6)  # past the imports, into the runs
    assert proc.poll() is None, proc.communicate()
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err
    assert err.strip().splitlines()[-1].startswith("interrupted: no ") and "Traceback" not in err, err
    assert list(tmp_path.iterdir()) == []
