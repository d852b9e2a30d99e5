"""Federal update, checkpoints, learned policies and a short seeded training run."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from learning import checkpoint
from learning.federal import FederalAverager, WeightAverage
from learning.forward import OneRow
from learning.handset import random_actions
from learning.learned import VARIANTS, LearnedPolicy, inputs
from learning.nets import Brain
from sim import samples as sample_set
from sim.methods import MethodError, make_policy
from sim.simulator import Simulator
from sim.training import Trainer
from step import rules
from step.config import NetConfig, SirlConfig, TrainConfig
from step.shapes import Shape, load_shape


def test_federal_update_is_the_hand_computed_momentum_step():
    va = FederalAverager({"w": torch.tensor([1.0, -2.0]), "b": torch.tensor([0.5])}, lr=0.1, momentum=0.9)
    grads = [
        {"w": torch.tensor([1.0, 3.0]), "b": torch.tensor([2.0])},
        {"w": torch.tensor([3.0, -1.0]), "b": torch.tensor([0.0])},
    ]
    va.apply(grads)  # mean g: w (2, 1), b (1); v = -0.1 g; theta += v
    assert torch.allclose(va.params["w"], torch.tensor([0.8, -2.1]))
    assert torch.allclose(va.params["b"], torch.tensor([0.4]))
    va.apply(grads)  # v = 0.9 * v - 0.1 g = (-0.38, -0.19), (-0.19)
    assert torch.allclose(va.params["w"], torch.tensor([0.42, -2.29]))
    assert torch.allclose(va.params["b"], torch.tensor([0.21]))
    assert va.version == 2


def test_federal_update_scales_a_long_mean_gradient_down_to_max_norm():
    va = FederalAverager({"w": torch.zeros(2), "b": torch.zeros(1)}, lr=0.1, momentum=0.9, max_norm=1.0)
    va.apply([{"w": torch.tensor([6.0, 0.0]), "b": torch.tensor([8.0])}])  # norm 10 -> 1
    assert torch.allclose(va.params["w"], torch.tensor([-0.06, 0.0]))
    assert torch.allclose(va.params["b"], torch.tensor([-0.08]))
    va.apply([{"w": torch.tensor([0.3, 0.0]), "b": torch.tensor([0.4])}])  # norm 0.5: as is
    assert torch.allclose(va.params["w"], torch.tensor([-0.06 - 0.054 - 0.03, 0.0]))


def test_federal_update_rejects_bad_gradients():
    va = FederalAverager({"w": torch.zeros(2), "b": torch.zeros(1)}, lr=0.1, momentum=0.9)
    with pytest.raises(ValueError, match="unknown parameter 'v'"):
        va.apply([{"v": torch.zeros(2)}])
    with pytest.raises(ValueError, match="lacks parameter 'w'"):
        va.apply([{"w": torch.zeros(2)}, {"b": torch.zeros(1)}])
    with pytest.raises(ValueError, match="shape"):
        va.apply([{"w": torch.zeros(3)}])
    assert va.version == 0 and torch.equal(va.params["w"], torch.zeros(2))


def test_federal_update_without_a_module_or_an_agent_is_zero_there_and_keeps_momentum():
    va = FederalAverager({"w": torch.tensor([1.0]), "b": torch.tensor([1.0])}, lr=0.1, momentum=0.5)
    va.apply([{"w": torch.tensor([2.0])}])  # b took no part: v_b = 0
    assert torch.allclose(va.params["w"], torch.tensor([0.8])) and torch.equal(va.params["b"], torch.tensor([1.0]))
    va.apply([])  # nobody acted: v = 0.5 v, theta += v
    assert torch.allclose(va.params["w"], torch.tensor([0.7])) and va.version == 2


def test_mean_of_per_agent_gradients_equals_one_backward_pass():
    """What the trainer computes in one pass is what the virtual agent would average."""
    torch.manual_seed(0)
    brain = Brain(7, NetConfig(hidden=8, layers=1))
    x = torch.randn(5, 7)
    target = torch.randn(5)
    per_agent = []
    for i in range(5):
        brain.zero_grad()
        ((brain.v_e(x[i]).squeeze() - target[i]) ** 2).backward()
        per_agent.append({k: p.grad.clone() for k, p in brain.trainable().items() if p.grad is not None})
    brain.zero_grad()
    ((brain.v_e(x).squeeze(-1) - target) ** 2).mean().backward()
    for k, p in brain.trainable().items():
        if p.grad is not None:
            assert torch.allclose(p.grad, torch.stack([g[k] for g in per_agent]).mean(0), atol=1e-6)


def small_trainer(tmp_path, method="sirl", seed=0, **train) -> Trainer:
    cfg = SirlConfig.model_validate({"train": {"runs": 4, "t_max": 10, **train}, "net": {"hidden": 32}})
    shape = load_shape("1")
    path = tmp_path / "samples.npz"
    if not path.exists():
        sample_set.save(sample_set.generate(0, cfg, shape="1", runs=8, steps=120, every=4), path, 0)
    return Trainer(VARIANTS[method], cfg, sample_set.load(path, cfg), shape, seed)


def save(tr: Trainer, path):
    checkpoint.save(
        path,
        method=tr.variant.name,
        cfg=tr.cfg,
        brain=tr.brain,
        va=tr.va,
        round=tr.round,
        seed=tr.seed,
        command="test",
        average=tr.average,
    )


def test_checkpoint_round_trip_and_resume_equals_uninterrupted(tmp_path):
    a = small_trainer(tmp_path)
    for _ in range(6):
        a.play_round()
    b = small_trainer(tmp_path)
    for _ in range(3):
        b.play_round()
    save(b, tmp_path / "ck.pt")
    c = small_trainer(tmp_path)
    c.brain, c.va, c.round, c.average = checkpoint.resume(tmp_path / "ck.pt", "sirl", c.cfg, 0)
    assert c.va.version == b.va.version and c.round == 3
    for _ in range(3):
        c.play_round()
    for (k, p), q in zip(a.brain.state_dict().items(), c.brain.state_dict().values()):
        assert torch.equal(p, q), k
    assert all(torch.equal(a.va.velocity[k], c.va.velocity[k]) for k in a.va.velocity)


def test_weight_average_is_the_mean_of_the_snapshots():
    avg = WeightAverage()
    for w in ([1.0, -2.0], [2.0, 0.0], [6.0, 5.0]):
        avg.fold({"w": torch.tensor(w)})
    assert avg.count == 3
    torch.testing.assert_close(avg.params["w"], torch.tensor([3.0, 1.0]))


def test_training_deploys_the_average_of_late_snapshots_and_resume_keeps_it(tmp_path):
    """6 rounds, a snapshot every 2 from half-way: the nets after rounds 4 and 6."""
    late = {"rounds": 6, "average_from": 0.5, "average_every": 2}
    a = small_trainer(tmp_path, **late)
    snapshots = []
    for _ in range(6):
        a.play_round()
        if a.round in (4, 6):
            snapshots.append({k: p.detach().clone() for k, p in a.brain.trainable().items()})
    assert a.average.count == 2
    save(a, tmp_path / "a.pt")
    deployed = checkpoint.policy(tmp_path / "a.pt", "sirl", a.cfg).brain.trainable()
    trained, _, _ = checkpoint.restore(tmp_path / "a.pt", "sirl", deployed=False)
    for k, p in a.brain.trainable().items():
        torch.testing.assert_close(deployed[k], (snapshots[0][k] + snapshots[1][k]) / 2, msg=k)
        assert torch.equal(trained.trainable()[k], p), k
    assert not torch.equal(deployed["policy.0.weight"], a.brain.trainable()["policy.0.weight"])
    b = small_trainer(tmp_path, **late)
    for _ in range(5):
        b.play_round()
    save(b, tmp_path / "b.pt")
    c = small_trainer(tmp_path, **late)
    c.brain, c.va, c.round, c.average = checkpoint.resume(tmp_path / "b.pt", "sirl", c.cfg, 0)
    assert c.average.count == 1
    c.play_round()
    assert all(torch.equal(c.average.params[k], v) for k, v in a.average.params.items())


def test_bad_checkpoints_are_refused_with_the_reason(tmp_path):
    tr = small_trainer(tmp_path)
    save(tr, tmp_path / "ok.pt")
    with pytest.raises(checkpoint.CheckpointError, match="no such file"):
        checkpoint.read(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(checkpoint.CheckpointError, match="junk.pt: not a readable"):
        checkpoint.read(tmp_path / "junk.pt")
    torch.save({"format": 1}, tmp_path / "partial.pt")
    with pytest.raises(checkpoint.CheckpointError, match="missing"):
        checkpoint.read(tmp_path / "partial.pt")
    with pytest.raises(checkpoint.CheckpointError, match="trained for 'sirl', not 'irl'"):
        checkpoint.restore(tmp_path / "ok.pt", "irl")
    other = SirlConfig.model_validate({**tr.cfg.model_dump(), "train": {**tr.cfg.train.model_dump(), "lr": 0.5}})
    with pytest.raises(checkpoint.CheckpointError, match=r"another config: train\.lr 0\.\d+ -> 0\.5$"):
        checkpoint.resume(tmp_path / "ok.pt", "sirl", other, 0)  # the setting, not the whole section
    with pytest.raises(checkpoint.CheckpointError, match="--seed 0, not 1"):
        checkpoint.resume(tmp_path / "ok.pt", "sirl", tr.cfg, 1)
    data = torch.load(tmp_path / "ok.pt", weights_only=True)
    torch.save({**data, "format": 1}, tmp_path / "old.pt")  # offsets over the radius: other inputs
    with pytest.raises(checkpoint.CheckpointError, match="old.pt: format 1, this version reads 3"):
        checkpoint.read(tmp_path / "old.pt")
    torch.save({**data, "average": {"count": 1}}, tmp_path / "avg.pt")
    with pytest.raises(checkpoint.CheckpointError, match="avg.pt: invalid weight average"):
        checkpoint.read(tmp_path / "avg.pt")
    params = {k: v.clone() for k, v in data["brain"].items() if "_target" not in k}
    params["policy.0.weight"] = torch.zeros(2, 2)
    torch.save({**data, "average": {"params": params, "count": 1}}, tmp_path / "avgshape.pt")
    with pytest.raises(checkpoint.CheckpointError, match="weight average does not fit at 'policy.0.weight'"):
        checkpoint.resume(tmp_path / "avgshape.pt", "sirl", tr.cfg, 0)
    data["brain"]["v_e.0.weight"] = torch.zeros(3, 3)
    torch.save(data, tmp_path / "shapes.pt")
    with pytest.raises(checkpoint.CheckpointError, match="nets do not fit"):
        checkpoint.restore(tmp_path / "shapes.pt")
    wider = SirlConfig.model_validate({**tr.cfg.model_dump(), "sensing": {"radius": tr.cfg.sensing.radius - 1}})
    with pytest.raises(checkpoint.CheckpointError, match="trained with sensing"):  # its inputs would mean else
        checkpoint.policy(tmp_path / "ok.pt", "sirl", wider)
    coarser = SirlConfig.model_validate(
        {**tr.cfg.model_dump(), "net": {**tr.cfg.net.model_dump(), "offset_scale": 12.0}}
    )
    with pytest.raises(checkpoint.CheckpointError, match="trained with net"):
        checkpoint.policy(tmp_path / "ok.pt", "sirl", coarser)
    assert checkpoint.policy(tmp_path / "ok.pt", "sirl", tr.cfg).variant.name == "sirl"


def test_short_training_improves_si_over_the_untrained_policy(tmp_path):
    tr = small_trainer(tmp_path)
    before = tr.test(runs=4, steps=80)
    for _ in range(80):
        tr.play_round()
    after = tr.test(runs=4, steps=80)
    assert after > before + 0.15, (before, after)


def test_learned_policy_is_deterministic_and_inputs_have_the_variant_size(tmp_path):
    shape = Shape("t", np.pad(np.ones((3, 3), bool), 3))
    for name, variant in VARIANTS.items():
        torch.manual_seed(0)
        policy = LearnedPolicy(Brain(variant.input_size, NetConfig(hidden=8)), variant, greedy=False)
        runs = [Simulator(shape, SirlConfig(), [3, 4]).run(policy, 15, record=True) for _ in range(2)]
        assert np.array_equal(runs[0].frames, runs[1].frames), name
        view = Simulator(shape, SirlConfig(), [3]).sense()
        assert inputs(view, variant).shape == (1, 9, variant.input_size)


@pytest.mark.parametrize("inputs_size", [7, 63])
def test_one_row_forward_equals_the_nets_and_follows_their_updates(inputs_size):
    torch.manual_seed(1)
    cfg = NetConfig(hidden=16, layers=3)
    brain = Brain(inputs_size, cfg)
    one = OneRow(inputs_size, cfg)
    assert list(one.shapes.items()) == [(k, tuple(p.shape)) for k, p in brain.trainable().items()]
    x = torch.randn(1, 40, inputs_size)
    for _ in range(2):  # the second time after an update, which the forward pass must follow
        one.load({k: p.detach().numpy() for k, p in brain.trainable().items()})
        priority, logits = brain.priority_and_logits(x)
        p, lg = one(x.numpy())
        assert p.shape == priority.shape and lg.shape == logits.shape and p.dtype == np.float32
        np.testing.assert_allclose(p, priority.numpy(), rtol=0, atol=1e-5)
        np.testing.assert_allclose(lg, logits.numpy(), rtol=0, atol=1e-5)
        brain.load_trainable({k: v + 0.5 for k, v in brain.trainable().items()})


def test_greedy_agent_without_attractor_stays_inside_and_explores_outside():
    """Two agents fill the two labeled cells, so nobody has an attractor; nets that always
    say Up are overruled: Stop inside, the counter-based random move outside."""
    brain = Brain(7, NetConfig(hidden=8))
    with torch.no_grad():
        brain.policy[-1].bias.copy_(torch.tensor([50.0, 0, 0, 0, 0]))
    shape = Shape("pair", np.pad(np.ones((1, 2), bool), 3))
    start = np.array([[3, 3], [3, 4], [0, 0], [6, 7]])
    sim = Simulator(shape, SirlConfig(), np.arange(8), start=np.broadcast_to(start, (8, 4, 2)))
    view = sim.sense()
    assert not view.has_attractor.any()
    _, action = LearnedPolicy(brain, VARIANTS["sirl"]).decide(view)
    assert (action[:, :2] == rules.STOP).all()
    np.testing.assert_array_equal(action[:, 2:], random_actions(view)[:, 2:])
    assert (action[:, 2:] != rules.UP).any()
    _, sampled = LearnedPolicy(brain, VARIANTS["sirl"], greedy=False).decide(view)  # training: the nets' own draw
    assert (sampled == rules.UP).all()


def test_methods_need_a_checkpoint_for_unbundled_learned_ones(tmp_path):
    with pytest.raises(MethodError, match="no bundled checkpoint"):
        make_policy("irl")
    with pytest.raises(MethodError, match="takes no --checkpoint"):
        make_policy("dc", tmp_path / "x.pt")
    tr = small_trainer(tmp_path, "irl")
    save(tr, tmp_path / "irl.pt")
    assert make_policy("irl", tmp_path / "irl.pt").variant.name == "irl"


def test_a_sample_set_smaller_than_a_round_is_refused_when_loaded(tmp_path):
    cfg = SirlConfig()  # a round plays 16 samples
    sample_set.save(sample_set.generate(0, cfg, shape="1", runs=1, steps=10, every=5), tmp_path / "two.npz", 0)
    with pytest.raises(ValueError, match="two.npz: 2 samples; a round plays 16 \\(train.runs\\)"):
        sample_set.load(tmp_path / "two.npz", cfg)
    assert len(sample_set.load(tmp_path / "two.npz", cfg.model_copy(update={"train": TrainConfig(runs=2)}))) == 2


def test_a_training_that_diverges_stops_with_an_error_and_saves_no_nan(tmp_path, capsys):
    """deploy.train with train.lr 1e30 exited 0 with NaN weights saved (which evaluate ran)."""
    from deploy import train as trainer

    settings = {"train": {"runs": 4, "t_max": 10, "lr": 1e30}, "net": {"hidden": 32}}
    (tmp_path / "cfg.json").write_text(json.dumps(settings))
    cfg = SirlConfig.model_validate(settings)
    sample_set.save(sample_set.generate(0, cfg, shape="4", runs=2, steps=24, every=4), tmp_path / "s.npz", 0)
    argv = ["--method", "sirl", "--out", str(tmp_path / "run"), "--rounds", "2", "--config", str(tmp_path / "cfg.json")]
    code = trainer.main([*argv, "--samples", str(tmp_path / "s.npz"), "--test-runs", "1", "--quiet"])
    assert code == 2
    err = " ".join(capsys.readouterr().err.split())
    assert "error: round 1: " in err and "is not finite: the training diverged" in err, err
    assert "nothing was saved" in err and not (tmp_path / "run" / "checkpoint.pt").exists()


def test_a_resumed_log_keeps_its_rounds_drops_a_cut_line_and_names_a_bad_one(tmp_path):
    from deploy.train import ConfigError, logged_before

    log = tmp_path / "log.jsonl"
    assert logged_before(log, 3) == []  # missing: the checkpoint is what resumes
    rows = [json.dumps({"round": r}) for r in range(1, 5)]
    log.write_text("\n".join(rows) + '\n{"round": 5, "eval_lo')  # a crash mid-line
    assert logged_before(log, 3) == rows[:2]
    log.write_text("\n".join([rows[0], "garbage", rows[1]]) + "\n")
    with pytest.raises(ConfigError, match="log.jsonl line 2: not a round's record"):
        logged_before(log, 3)


def test_reproduce_never_takes_a_training_of_other_rounds_as_its_own(tmp_path):
    """deploy.reproduce reused whatever checkpoint --train-dir held (cut short at round 10 of
    40, or of --rounds 1 for a --rounds 1000 table) and wrote the README as if it were."""
    from deploy import reproduce

    cfg = SirlConfig.model_validate({"train": {"rounds": 1}})
    brain = Brain(VARIANTS["sirl"].input_size, cfg.net)
    va = FederalAverager.for_training(brain.trainable(), cfg.train)
    average = WeightAverage({k: p.detach().clone() for k, p in brain.trainable().items()}, 0)
    run = tmp_path / "sirl"
    run.mkdir()
    kwargs = {"method": "sirl", "cfg": cfg, "brain": brain, "va": va, "round": 1, "seed": 0, "command": "test"}
    checkpoint.save(run / "checkpoint.pt", **kwargs, average=average)
    with pytest.raises(SystemExit, match="trained with another config: train.rounds 1 -> 40"):
        reproduce.ensure_trained("sirl", run, rounds=40)
    assert reproduce.ensure_trained("sirl", run, rounds=1) == run / "checkpoint.pt"  # finished: taken as it is


def test_a_sample_set_of_another_medium_is_refused_with_a_way_out(tmp_path):
    """Its hint said `deploy.samples --out PATH`, which makes only sets of "4", under the default config."""
    sample_set.save(sample_set.generate(0, SirlConfig(), shape="1", runs=1, steps=10, every=5), tmp_path / "s.npz", 0)
    other = SirlConfig.model_validate({"medium": {"decay": 0.5}, "train": {"runs": 2}})
    with pytest.raises(ValueError, match="give another --samples path, or move this one away"):
        sample_set.load(tmp_path / "s.npz", other)


def test_deploy_train_does_not_resume_a_bus_training(tmp_path):
    """A run_swarm.py --train checkpoint holds the swarm's config (train.rounds 1000, runs 16)
    and the bus's rounds: deploy.train --resume went on from it as if it had trained them."""
    tr = small_trainer(tmp_path)
    cfg, path = tr.cfg, tmp_path / "bus.pt"
    checkpoint.save(
        path, method="sirl", cfg=cfg, brain=tr.brain, va=tr.va, round=2, seed=0, command=checkpoint.BUS_COMMAND
    )
    with pytest.raises(checkpoint.CheckpointError, match="made by a training over the bus"):
        checkpoint.resume(path, "sirl", cfg, 0)
    assert checkpoint.policy(path, "sirl").variant.name == "sirl"  # evaluated and served as before
