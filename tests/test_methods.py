"""The method registry (sim.methods): every entry makes its policy, the refusals, and the
README's table of methods is the registry's own rendering."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from learning.learned import VARIANTS, LearnedPolicy
from sim import methods
from sim.methods import MethodError, default_checkpoint, make_agent_policy, make_policy
from step.config import NetConfig

README = Path(__file__).resolve().parents[1] / "README.md"
START, END = "<!-- methods:start -->", "<!-- methods:end -->"


def readme_table() -> str:
    text = README.read_text()
    assert text.count(START) == 1 and text.count(END) == 1, f"README.md needs one {START} ... {END} block"
    return text.split(START, 1)[1].split(END, 1)[0].strip()


def test_readme_table_is_the_registry():
    assert readme_table() == methods.table(), "README.md's methods table is stale: paste `python -m sim.methods`"


def test_table_has_a_row_per_method():
    rows = methods.table().splitlines()[2:]
    assert [re.match(r"\| `([^`]+)` \|", r).group(1) for r in rows] == [m.name for m in methods.METHODS]


def test_registry_order_and_kinds():
    assert methods.learned() == ["sirl", "sirl-a", "sirl-ws", "irl", "jl", "irl-o", "jl-o", "sirl-w"]
    assert methods.baselines() == ["dc", "cs", "oracle", "random"]
    assert {m.name: m.kind for m in methods.METHODS if not m.learned} == {
        "dc": "hand-set",
        "cs": "central",
        "oracle": "central",
        "random": "hand-set",
    }
    assert sorted(methods.names()) == sorted(m.name for m in methods.METHODS)
    assert len({m.name for m in methods.METHODS}) == len(methods.METHODS)


def test_every_learned_variant_is_registered_with_its_variant():
    assert set(methods.learned()) == set(VARIANTS)
    for name in methods.learned():
        assert methods.get(name).variant is VARIANTS[name]


def test_only_sirl_and_sirl_w_have_a_bundled_checkpoint():
    assert [m.name for m in methods.METHODS if m.bundled] == ["sirl", "sirl-w"]
    path = default_checkpoint("sirl")
    assert path is not None and path.is_file() and path.parts[-3:] == ("learning", "data", "sirl.pt")
    assert default_checkpoint("irl") is None and default_checkpoint("dc") is None
    assert default_checkpoint("nope") is None


@pytest.mark.parametrize("name", [m.name for m in methods.METHODS])
def test_every_method_makes_a_policy(name):
    method = methods.get(name)
    if method.learned and method.checkpoint is None:
        with pytest.raises(MethodError, match="no bundled checkpoint"):
            make_policy(name)
        return
    policy = make_policy(name)
    assert hasattr(policy, "decide") and policy.neighbourhood in ("moore", "von_neumann", "none")
    assert make_policy(name.upper()) is not policy  # a fresh one each time, any case
    if method.learned:
        assert isinstance(policy, LearnedPolicy) and policy.variant is method.variant


@pytest.mark.parametrize("name", [m.name for m in methods.METHODS])
def test_agent_process_policy_or_refusal(name):
    method = methods.get(name)
    if not method.one_agent:
        with pytest.raises(MethodError, match="needs more than one agent can sense"):
            make_agent_policy(name, NetConfig())
        return
    policy = make_agent_policy(name, NetConfig())
    assert hasattr(policy, "decide")
    if method.learned:
        assert isinstance(policy, LearnedPolicy) and policy.variant is method.variant


def test_agent_process_refuses_central_and_block_input_methods():
    assert [m.name for m in methods.METHODS if not m.one_agent] == ["jl", "jl-o", "cs", "oracle"]
    for name in ("cs", "oracle", "jl", "JL-O"):
        with pytest.raises(MethodError, match="in-process only"):
            make_agent_policy(name, NetConfig())


def test_unknown_method_names_the_choices():
    for call in (
        lambda: make_policy("sirl-zz"),
        lambda: methods.get("sirl-zz"),
        lambda: make_agent_policy("sirl-zz", NetConfig()),
    ):
        with pytest.raises(MethodError, match="'sirl-zz': unknown; choose from cs, dc, oracle, random, irl") as err:
            call()
        assert all(name in str(err.value) for name in methods.names())


@pytest.mark.parametrize("name", ["dc", "random", "cs", "oracle"])
def test_handset_and_central_refuse_a_checkpoint(name, tmp_path):
    with pytest.raises(MethodError, match="takes no --checkpoint"):
        make_policy(name, tmp_path / "x.pt")


def test_a_method_is_either_learned_or_made():
    with pytest.raises(TypeError):
        methods.Method("x", "hand-set", "nothing to make")
    with pytest.raises(TypeError):
        methods.Method("x", "learned", "no variant", make=lambda: None)
    with pytest.raises(TypeError):
        methods.Method("x", "hand-set", "bundled", make=lambda: None, bundled="data/x.pt")
