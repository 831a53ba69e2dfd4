"""fast_sac.py: the squashed Gaussian, the temperature, the soft distributional target, the run
directory with resume, and bad input stopping early."""

import csv
import math
from pathlib import Path

import numpy as np
import pytest
import torch

import fast_sac
from fast_sac import Actor, squashed_gaussian_log_prob, temperature_loss

REPO = Path(__file__).resolve().parents[1]
# --num-workers 1: the envs step in this process (worker processes take seconds to start; tests/test_gym_vec.py
# shows they give the same data)
TINY = ["--device", "cpu", "--num-envs", "2", "--num-eval-envs", "2", "--batch-size", "32",
        "--actor-hidden-dims", "16", "--critic-hidden-dims", "16", "--num-atoms", "11", "--buffer-size", "500",
        "--num-updates", "2", "--num-workers", "1"]


# --- the tanh-squashed Gaussian ---------------------------------------------------------------


def test_log_prob_matches_a_numerical_change_of_variables():
    """log p(tanh(u)) = log N(u; mean, std) - log|d tanh/du|, the derivative by central differences in float64."""
    g = torch.Generator().manual_seed(0)
    mean = torch.randn(4000, 3, generator=g, dtype=torch.float64) * 2
    log_std = torch.empty(4000, 3, dtype=torch.float64).uniform_(-5.0, 1.0, generator=g)
    u = mean + log_std.exp() * torch.randn(4000, 3, generator=g, dtype=torch.float64)
    # beyond |u| = 6 the differences of float64 tanh values near +-1 lose too many digits
    # (test_log_prob_stays_finite_and_exact_where_tanh_saturates covers that range)
    u = u.clamp(-6.0, 6.0)
    h = 1e-5
    derivative = (torch.tanh(u + h) - torch.tanh(u - h)) / (2 * h)
    reference = (torch.distributions.Normal(mean, log_std.exp()).log_prob(u) - derivative.log()).sum(-1)
    ours = squashed_gaussian_log_prob(u, mean, log_std)
    torch.testing.assert_close(ours, reference, rtol=0, atol=1e-5)


def test_log_prob_stays_finite_and_exact_where_tanh_saturates():
    # at |u| = 30, 1 - tanh(u)^2 is 3.5e-26: float32 tanh(u) is exactly +-1 and log(1 - a^2) would be -inf
    u = torch.tensor([[-30.0], [30.0]])
    zeros = torch.zeros(2, 1)
    ours = squashed_gaussian_log_prob(u, u, zeros)  # u at the mean: log N = -log(2 pi) / 2
    expected = -0.5 * math.log(2 * math.pi) - (math.log(4.0) - 60.0 - 2 * math.log1p(math.exp(-60.0)))
    torch.testing.assert_close(ours, torch.full((2,), expected), rtol=1e-6, atol=0)


@pytest.mark.parametrize("mean,std", [(0.0, 0.08), (0.3, 0.5), (-1.0, 0.9), (0.5, 1.0)])
def test_density_of_the_squashed_action_integrates_to_one(mean, std):
    # p(a) over a fine grid of (-1, 1); std 0.9 and 1.0 are bimodal (mass piles up near +-1)
    a = torch.linspace(-1 + 1e-9, 1 - 1e-9, 400_001, dtype=torch.float64)
    u = torch.atanh(a).unsqueeze(1)
    log_std = torch.full_like(u, math.log(std))
    density = squashed_gaussian_log_prob(u, torch.full_like(u, mean), log_std).exp().numpy()
    assert np.trapezoid(density, a.numpy()) == pytest.approx(1.0, abs=1e-3)


def test_actor_samples_are_reparameterised_and_log_std_is_bounded():
    torch.manual_seed(0)
    actor = Actor(3, 2, (16,), init_scale=1.0, log_std_min=-5.0, log_std_max=0.0)
    obs = torch.randn(512, 3) * 50  # large inputs drive the log-std head to both bounds
    mean, log_std = actor(obs)
    assert log_std.min() >= -5.0 and log_std.max() <= 0.0
    assert log_std.min() < -4.9 and log_std.max() > -0.1
    torch.manual_seed(1)
    actions, log_pi = actor.sample(obs[:8] / 50)
    assert actions.abs().max() < 1.0 and log_pi.shape == (8,)
    # recover the pre-tanh sample and recompute its log-prob with torch.distributions
    mean, log_std = actor(obs[:8] / 50)
    u = torch.atanh(actions.double())
    reference = torch.distributions.Normal(mean.double(), log_std.double().exp()).log_prob(u)
    reference = (reference - torch.log1p(-actions.double() ** 2)).sum(-1)
    torch.testing.assert_close(log_pi.double(), reference, rtol=0, atol=1e-3)
    # reparameterised: the log-prob and the actions carry gradients back to the actor
    (log_pi.sum() + actions.sum()).backward()
    assert actor.mean_head.weight.grad.abs().sum() > 0 and actor.log_std_head.weight.grad.abs().sum() > 0
    # the deterministic (evaluation) action is tanh(mean)
    torch.testing.assert_close(actor.deterministic(obs[:8] / 50), torch.tanh(mean))


def test_small_init_starts_at_the_middle_of_the_log_std_range():
    actor = Actor(3, 4, (32, 32), init_scale=1e-4, log_std_min=-5.0, log_std_max=0.0)
    mean, log_std = actor(torch.randn(64, 3))
    assert mean.abs().max() < 1e-2
    torch.testing.assert_close(log_std, torch.full_like(log_std, -2.5), atol=1e-2, rtol=0)


# --- the temperature --------------------------------------------------------------------------


def test_temperature_gradient_sign():
    target_entropy = -2.0
    for log_pi_value, entropy_below_target in ((3.0, True), (0.5, False)):  # entropy -3 < -2; -0.5 > -2
        log_alpha = torch.tensor(math.log(0.1), requires_grad=True)
        log_pi = torch.full((16,), log_pi_value, requires_grad=True)
        temperature_loss(log_alpha, log_pi, target_entropy).backward()
        # d loss / d log_alpha = entropy - target
        assert log_alpha.grad.item() == pytest.approx(-log_pi_value - target_entropy)
        assert (log_alpha.grad.item() < 0) == entropy_below_target
        assert log_pi.grad is None  # the policy is not pushed by the temperature loss


def small_args(**overrides):
    argv = ["--env", "Pendulum-v1", "--device", "cpu", "--num-envs", "4", "--batch-size", "64",
            "--actor-hidden-dims", "32", "32", "--critic-hidden-dims", "32", "32", "--num-atoms", "21"]
    for key, value in overrides.items():
        flag = key.replace("_", "-")
        if isinstance(value, bool):  # tyro's boolean flags: --use-cdq / --no-use-cdq
            argv.append(f"--{flag}" if value else f"--no-{flag}")
        else:
            argv += [f"--{flag}", str(value)]
    return fast_sac.parse_args(argv)[0]


def random_batch(batch_size, num_obs=3, num_actions=1, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {
        "obs": torch.randn(batch_size, num_obs, generator=g),
        "critic_obs": torch.randn(batch_size, num_obs, generator=g),
        "actions": torch.rand(batch_size, num_actions, generator=g) * 2 - 1,
        "rewards": torch.randn(batch_size, generator=g),
        "next_obs": torch.randn(batch_size, num_obs, generator=g),
        "next_critic_obs": torch.randn(batch_size, num_obs, generator=g),
        "bootstrap": (torch.rand(batch_size, generator=g) > 0.1).float(),
        "discount": torch.full((batch_size,), 0.99),
    }


@pytest.mark.parametrize("scale,grows", [(-5.0, True), (5.0, False)])
def test_actor_update_moves_alpha_towards_the_target_entropy(scale, grows):
    # scale -5: target entropy +5 nats, above anything a 1-D squashed Gaussian reaches (at most log 2);
    # scale 5: target -5 nats, far below the initial policy's (about -1): alpha must fall
    args = small_args(target_entropy_scale=scale, init_alpha=0.1, alpha_lr=0.01)
    torch.manual_seed(0)
    agent = fast_sac.FastSAC(args, 3, 3, 1, "cpu")
    assert agent.target_entropy == pytest.approx(-scale)
    alphas = [agent.log_alpha.exp().item()]
    for seed in range(3):
        metrics = agent.update_actor(random_batch(64, seed=seed))
        alphas.append(metrics["alpha"].item())
    steps = np.diff(alphas)
    assert (steps > 0).all() if grows else (steps < 0).all(), alphas
    assert metrics["entropy"].item() < 0.7  # below log 2, the most a 1-D squashed Gaussian has


def test_fixed_alpha_without_autotune():
    agent = fast_sac.FastSAC(small_args(autotune=False, init_alpha=0.05), 3, 3, 1, "cpu")
    for seed in range(2):
        metrics = agent.update_actor(random_batch(64, seed=seed))
    assert metrics["alpha"].item() == pytest.approx(0.05) and "alpha_loss" not in metrics


# --- the soft distributional target -----------------------------------------------------------


def make_constant(critic):
    """On the support -5..5, critic 0 puts all mass on z = 2 and critic 1 on z = 4, for every input."""
    with torch.no_grad():
        last = critic.net[-1]
        last.weight.zero_()
        last.bias.fill_(-50.0)
        last.bias[0, 0, 7] = 50.0
        last.bias[1, 0, 9] = 50.0


def test_soft_target_shifts_the_support_by_minus_alpha_log_pi(monkeypatch):
    # support at the integers -5..5; target critics put all mass on z = 2 (critic 0) and z = 4 (critic 1)
    args = small_args(v_min=-5.0, v_max=5.0, num_atoms=11, init_alpha=0.5)
    agent = fast_sac.FastSAC(args, 3, 3, 1, "cpu")
    make_constant(agent.target_critic)
    batch = random_batch(4)
    batch["rewards"] = torch.tensor([1.0, 1.0, 1.0, -1.0])
    batch["bootstrap"] = torch.tensor([1.0, 1.0, 0.0, 1.0])
    batch["discount"] = torch.tensor([1.0, 0.5, 1.0, 1.0])
    log_pi = torch.tensor([2.0, -2.0, 2.0, 0.0])  # alpha * log_pi = 1, -1, 1, 0
    monkeypatch.setattr(agent.actor, "sample", lambda obs: (torch.zeros(len(obs), 1), log_pi))
    captured = {}
    original = fast_sac.project_distribution

    def spy(*arguments):
        captured["target"] = original(*arguments)
        return captured["target"]

    monkeypatch.setattr(fast_sac, "project_distribution", spy)
    agent.update_critic(batch)
    # CDQ picks z = 2; target value r + discount * bootstrap * (2 - alpha * log_pi):
    # 1 + (2 - 1) = 2;  1 + 0.5 (2 + 1) = 2.5;  terminal: 1 (no entropy term);  -1 + 2 = 1
    support = torch.arange(-5.0, 6.0)
    expected_values = torch.tensor([2.0, 2.5, 1.0, 1.0])
    torch.testing.assert_close((captured["target"] * support).sum(-1), expected_values, atol=1e-4, rtol=0)
    torch.testing.assert_close(captured["target"][1, 7:9], torch.tensor([0.5, 0.5]), atol=1e-4, rtol=0)
    # without CDQ each critic's own target: critic 0's as above, critic 1's (z = 4) higher by
    # discount x 2 where it bootstraps
    agent.args.use_cdq = False
    agent.update_critic(batch)
    assert captured["target"].shape == (2, 4, 11)
    expected_values = torch.tensor([[2.0, 2.5, 1.0, 1.0], [4.0, 3.5, 1.0, 3.0]])
    torch.testing.assert_close((captured["target"] * support).sum(-1), expected_values, atol=1e-4, rtol=0)


def constant_critic_agent(args):
    """An agent whose online critics say Q = 2 (critic 0) and Q = 4 (critic 1) for every input."""
    torch.manual_seed(0)
    agent = fast_sac.FastSAC(args, 3, 3, 1, "cpu")
    make_constant(agent.critic)
    return agent


@pytest.mark.parametrize("use_cdq,q_value", [(True, 2.0), (False, 3.0)])
def test_actor_loss_is_alpha_log_pi_minus_q(use_cdq, q_value):
    args = small_args(v_min=-5.0, v_max=5.0, num_atoms=11, init_alpha=0.5, autotune=False, use_cdq=use_cdq)
    agent, reference = constant_critic_agent(args), constant_critic_agent(args)
    critic_before = [p.clone() for p in agent.critic.parameters()]
    batch = random_batch(64)
    torch.manual_seed(1)
    loss = agent.update_actor(batch)["actor_loss"]
    torch.manual_seed(1)  # the same noise, through the same (not yet updated) actor
    _, log_pi = reference.actor.sample(reference.normalize(batch["obs"], batch["critic_obs"])[0])
    # Q: the smaller of the twin expected values with CDQ, their mean without
    assert loss.item() == pytest.approx((0.5 * log_pi - q_value).mean().item(), abs=1e-4)
    for before, after in zip(critic_before, agent.critic.parameters()):
        assert torch.equal(before, after)  # the actor step leaves the critic alone
    assert any(not torch.equal(a, b) for a, b in zip(agent.actor.parameters(), reference.actor.parameters()))


# --- checkpoints and the run directory --------------------------------------------------------


def test_checkpoint_round_trip_gives_identical_actions_and_losses(tmp_path):
    args = small_args()
    torch.manual_seed(0)
    agent = fast_sac.FastSAC(args, 3, 3, 1, "cpu")
    for seed in range(3):
        agent.obs_norm.update(random_batch(64, seed=seed)["obs"])
        agent.critic_obs_norm.update(random_batch(64, seed=seed)["critic_obs"])
        agent.update_critic(random_batch(64, seed=seed))
        agent.update_actor(random_batch(64, seed=seed))
        agent.soft_update()
    path = tmp_path / "ckpt.pt"
    fast_sac.save_checkpoint(path, agent, args, {"iteration": 3, "updates": 3, "wall_time_s": 1.0})

    checkpoint = fast_sac.load_checkpoint(path)
    restored = fast_sac.FastSAC(fast_sac.Args(**checkpoint["config"]), 3, 3, 1, "cpu")
    restored.load_full_state(checkpoint["agent"])
    assert restored.log_alpha.item() == agent.log_alpha.item() != math.log(args.init_alpha)
    obs = random_batch(16, seed=99)["obs"]
    assert torch.equal(agent.act(agent.obs_norm(obs)), restored.act(restored.obs_norm(obs)))
    for seed in (10, 11):  # the optimiser states (alpha's too) must match, or the second step would differ
        torch.manual_seed(seed)
        expected = agent.update_critic(random_batch(64, seed=seed))
        expected_actor = agent.update_actor(random_batch(64, seed=seed))
        torch.manual_seed(seed)
        got = restored.update_critic(random_batch(64, seed=seed))
        got_actor = restored.update_actor(random_batch(64, seed=seed))
        assert torch.equal(expected["critic_loss"], got["critic_loss"])
        assert torch.equal(expected_actor["actor_loss"], got_actor["actor_loss"])
        assert torch.equal(expected_actor["alpha"], got_actor["alpha"])


def test_checkpoint_from_a_gpu_run_takes_this_devices_optimizer_flags():
    """A CUDA run saves capturable/fused Adam groups; resumed on the CPU (or the other way round) the
    optimisers must keep this run's flags, which also decide where load_state_dict puts Adam's steps."""
    args = small_args()
    agent = fast_sac.FastSAC(args, 3, 3, 1, "cpu")
    agent.update_critic(random_batch(64))
    agent.update_actor(random_batch(64))
    state = agent.full_state()
    names = ("critic_optimizer", "actor_optimizer", "alpha_optimizer")
    for name in names:
        for group in state[name]["param_groups"]:
            group.update(capturable=True, fused=True)  # as fast_sac.py writes them on CUDA
    restored = fast_sac.FastSAC(args, 3, 3, 1, "cpu")
    restored.load_full_state(state)
    for name in names:
        assert [(g["capturable"], g["fused"]) for g in getattr(restored, name).param_groups] == [(False, False)]


def read_rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_run_writes_metrics_and_checkpoint_then_resumes(tmp_path):
    out = tmp_path / "run"
    fast_sac.main(["--env", "Pendulum-v1", "--total-steps", "400", "--out", str(out), "--log-interval", "50",
                   "--eval-interval", "100", "--learning-starts", "60", *TINY])
    rows = read_rows(out / "metrics.csv")
    assert [int(r["env_steps"]) for r in rows] == [100, 200, 300, 400]
    for key in ("wall_time_s", "eval_return", "critic_loss", "actor_loss", "env_steps_per_s", "q_mean", "alpha",
                "alpha_loss", "entropy"):
        assert key in rows[0]
    assert math.isnan(float(rows[0]["critic_loss"]))  # the first row came before the first update ...
    assert math.isfinite(float(rows[-1]["critic_loss"])) and float(rows[-1]["alpha"]) > 0  # ... later ones not
    assert float(rows[-1]["eval_return"]) < 0  # Pendulum returns are negative: a real evaluation ran
    assert (out / "config.yaml").exists() and list(out.glob("events.out.tfevents.*"))
    final = torch.load(out / "checkpoints" / "final.pt", weights_only=False)
    assert final["algorithm"] == "fast_sac"
    assert final["counters"]["iteration"] == 200 and final["config"]["total_steps"] == 400
    assert final["counters"]["updates"] == 2 * (200 - 60)  # num_updates x iterations after learning_starts
    assert final["agent"]["modules"]["log_alpha"].item() != pytest.approx(math.log(0.001))  # alpha was learned

    # continue to 600 steps in the same run directory
    fast_sac.main(["--resume", str(out / "checkpoints" / "final.pt"), "--total-steps", "600"])
    rows = read_rows(out / "metrics.csv")
    assert [int(r["env_steps"]) for r in rows] == [100, 200, 300, 400, 500, 600]
    assert float(rows[-1]["wall_time_s"]) > float(rows[3]["wall_time_s"])  # clock carried over
    resumed = torch.load(out / "checkpoints" / "final.pt", weights_only=False)
    assert resumed["counters"]["iteration"] == 300
    assert resumed["config"]["batch_size"] == 32  # the checkpoint's config, not hparams.yaml's
    assert resumed["config"]["learning_starts"] == 60
    # the buffer refills for learning_starts iterations, then updates continue
    assert resumed["counters"]["updates"] == final["counters"]["updates"] + 2 * (100 - 60)

    # a checkpoint written before a field existed resumes with hparams.yaml's value for its env
    del final["config"]["batch_size"]
    torch.save(final, out / "checkpoints" / "older.pt")
    args, _ = fast_sac.parse_args(["--resume", str(out / "checkpoints" / "older.pt")])
    assert args.batch_size == 256 and args.learning_starts == 60  # hparams.yaml for Pendulum-v1; the checkpoint


def test_hparams_resolve_for_fast_sac():
    args = small_args()
    assert (args.log_std_min, args.log_std_max, args.init_alpha, args.autotune) == (-5.0, 0.0, 0.001, True)
    assert (args.v_min, args.v_max, args.num_envs) == (-1600.0, 0.0, 4)  # the Pendulum-v1 task entry
    assert fast_sac.parse_args(["--env", "HalfCheetah-v5"])[0].batch_size == 8192  # the gymnasium suite
    assert fast_sac.parse_args(["--env", "h1hand-reach-v0"])[0].v_max == 2000.0  # a task's support
    # every key under a fast_sac: mapping anywhere in hparams.yaml is a field of fast_sac.Args
    import yaml

    spec = yaml.safe_load((REPO / "hparams.yaml").read_text())
    layers = [spec["defaults"], *spec["suites"].values(), *spec["tasks"].values()]
    fields = {f.name for f in fast_sac.dataclasses.fields(fast_sac.Args)}
    sections = [layer["fast_sac"] for layer in layers if layer and "fast_sac" in layer]
    assert len(sections) > 10 and all(set(section) <= fields for section in sections)


def run_bad(argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        fast_sac.main(argv)
    captured = capsys.readouterr()
    code = exit_info.value.code
    return code if isinstance(code, str) else captured.err


@pytest.mark.parametrize(
    "extra,message",
    [
        (["--num-envs", "0"], "--num-envs must be positive, got 0"),
        (["--batch-size", "5000", "--buffer-size", "100"],
         "--batch-size 5000 is larger than the replay buffer holds (buffer_size x num_envs = 400)"),
        (["--v-min", "5", "--v-max", "5"], "--v-min (5.0) must be below --v-max (5.0)"),
        (["--log-std-min", "0", "--log-std-max", "-5"], "--log-std-min (0.0) must be below --log-std-max (-5.0)"),
        (["--init-alpha", "0"], "--init-alpha must be positive (alpha = exp(log_alpha)), got 0.0"),
        (["--init-alpha", "inf"], "--init-alpha must be a finite number, got inf"),
        (["--target-entropy-scale", "nan"], "--target-entropy-scale must be a finite number, got nan"),
        (["--actor-lr", "1e-3", "--critic-lr-end", "nan"], "--critic-lr-end must be a finite number, got nan"),
        (["--eval-interval", "5000", "--render-interval", "3000"],
         "--render-interval 3000 must be a multiple of --eval-interval 5000: videos are recorded at evaluations"),
        (["--alpha-lr", "-1"], "learning rates must be >= 0"),
        (["--learning-starts", "-5"], "--learning-starts must be >= 0, got -5"),
        (["--max-wall-time-s", "-1"], "--max-wall-time-s must be >= 0 (0: no limit), got -1.0"),
        (["--domain-randomization"], "--domain-randomization True is not supported by gymnasium envs"),
        (["--seed", "-1"], "--seed must be in [0, 2**32), got -1"),
        (["--episode-length", "0"], "--episode-length must be positive (or unset for the task's own), got 0"),
        (["--critic-hidden-dims", "-3", "4"], "hidden dims must be positive"),
        (["--weight-decay", "-1"], "--weight-decay must be >= 0, got -1.0"),
        (["--max-grad-norm", "-1"], "--max-grad-norm must be >= 0 (0: no clipping), got -1.0"),
        (["--actor-init-scale", "-1"], "--actor-init-scale must be >= 0, got -1.0"),
        (["--num-workers", "3"], "--num-workers 3 does not divide --num-envs 4 (every worker steps the same number"),
    ],
)
def test_impossible_values_stop_before_anything_is_written(tmp_path, capsys, extra, message):
    out = tmp_path / "run"
    text = run_bad(["--env", "Pendulum-v1", "--num-envs", "4", "--out", str(out), *extra], capsys)
    assert text.startswith("fast_sac.py: error: ") and message in text
    assert not out.exists()


def test_fast_td3_flags_and_bad_hparams_entries_are_named(tmp_path, capsys, monkeypatch):
    out = tmp_path / "run"
    text = run_bad(["--env", "Pendulum-v1", "--policy-noise", "0.2", "--out", str(out)], capsys)
    assert "Unrecognized options: --policy-noise" in text  # SAC has no target policy smoothing
    bad = tmp_path / "hparams.yaml"
    original = (REPO / "hparams.yaml").read_text()
    assert original.count("    init_alpha: 0.001") == 1
    bad.write_text(original.replace("    init_alpha: 0.001", "    init_alpha: 0.001\n    std_min: 0.1", 1))
    monkeypatch.setattr(fast_sac, "HPARAMS_PATH", bad)
    text = run_bad(["--env", "Pendulum-v1", "--out", str(out)], capsys)
    assert text == "fast_sac.py: error: hparams.yaml: defaults.fast_sac has unknown keys ['std_min']; remove them"
    bad.write_text(original.replace("    init_alpha: 0.001", "    init_alpha: small", 1))
    text = run_bad(["--env", "Pendulum-v1", "--out", str(out)], capsys)
    assert text == "fast_sac.py: error: hparams.yaml: init_alpha must be <class 'float'>, got 'small'"
    assert not out.exists()


def test_foreign_and_corrupt_checkpoints_are_refused_and_left_alone(tmp_path, capsys):
    bad = tmp_path / "final.pt"
    bad.write_bytes(b"not a checkpoint at all")
    text = run_bad(["--resume", str(bad)], capsys)
    assert text == (f"fast_sac.py: error: {bad} is not a readable fast_sac.py checkpoint; pass a checkpoints/*.pt "
                    "written by fast_sac.py")
    assert bad.read_bytes() == b"not a checkpoint at all"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["final.pt"]
    td3 = tmp_path / "td3.pt"
    torch.save({"algorithm": "fast_td3", "config": {}}, td3)  # what fast_td3.py writes at the top level
    text = run_bad(["--resume", str(td3)], capsys)
    assert text == (f"fast_sac.py: error: {td3} was written by fast_td3.py, not fast_sac.py; "
                    f"resume it with python fast_td3.py --resume {td3}")
    other = tmp_path / "other.pt"
    torch.save({"algorithm": ["fast_sac"], "config": {}}, other)  # no script writes such a tag
    text = run_bad(["--resume", str(other)], capsys)
    assert text == f"fast_sac.py: error: {other} is not a fast_sac.py checkpoint; pass a file from <run>/checkpoints/"


def test_resume_refuses_a_different_env_or_architecture(tmp_path, capsys):
    args = small_args()
    path = tmp_path / "final.pt"
    fast_sac.save_checkpoint(path, fast_sac.FastSAC(args, 3, 3, 1, "cpu"), args,
                             {"iteration": 1, "updates": 0, "wall_time_s": 0.0})
    text = run_bad(["--resume", str(path), "--critic-hidden-dims", "64"], capsys)
    assert text == ("fast_sac.py: error: --critic-hidden-dims cannot change on resume (the checkpoint has "
                    "--critic-hidden-dims 32 32); start a new run instead")
    text = run_bad(["--resume", str(path), "--env", "HalfCheetah-v5"], capsys)
    assert text == ("fast_sac.py: error: --env cannot change on resume (the checkpoint has --env Pendulum-v1); "
                    "start a new run instead")
    text = run_bad(["--resume", str(path), "--obs-normalization" if not args.obs_normalization
                    else "--no-obs-normalization"], capsys)
    assert text.startswith("fast_sac.py: error: --obs-normalization cannot change on resume")
    text = run_bad(["--resume", str(path), "--init-alpha", str(args.init_alpha * 10)], capsys)
    assert text == ("fast_sac.py: error: --init-alpha only sets a new run's starting temperature; a resumed run "
                    f"goes on from the checkpoint's alpha (it started at {args.init_alpha}): drop the flag, "
                    "or start a new run")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["final.pt"]


def test_incomplete_or_misfitting_checkpoint_is_refused_and_left_alone(tmp_path, capsys, monkeypatch):
    args = small_args()
    misfit = tmp_path / "misfit.pt"
    # networks for a 4-dimensional observation (Pendulum's has 3): only the agent built for the env finds it
    fast_sac.save_checkpoint(misfit, fast_sac.FastSAC(args, 4, 4, 1, "cpu"), args,
                             {"iteration": 1, "updates": 0, "wall_time_s": 0.0})
    incomplete = tmp_path / "incomplete.pt"
    torch.save({key: value for key, value in torch.load(misfit, weights_only=False).items() if key != "agent"},
               incomplete)
    out = tmp_path / "resumed"
    text = run_bad(["--resume", str(incomplete), "--out", str(out)], capsys)
    assert text == (f"fast_sac.py: error: {incomplete} is not a complete fast_sac.py checkpoint (no agent); "
                    "pass a file from <run>/checkpoints/")
    # the layout, down to the counter a resume of final.pt reads first (it gave KeyError: 'iteration')
    no_iteration = torch.load(misfit, weights_only=False)
    del no_iteration["counters"]["iteration"]
    final = tmp_path / "final.pt"
    torch.save(no_iteration, final)
    text = run_bad(["--resume", str(final), "--out", str(out)], capsys)
    assert text == (f"fast_sac.py: error: {final} is not a complete fast_sac.py checkpoint (no counters.iteration); "
                    "pass a file from <run>/checkpoints/")
    text = run_bad(["--resume", str(misfit), "--out", str(out), "--num-eval-envs", "2"], capsys)
    assert text.startswith(f"fast_sac.py: error: checkpoint {misfit} does not load into Pendulum-v1's agent "
                           "(Error(s) in loading state_dict for FastSAC: size mismatch for ")
    assert text.endswith("); resume a checkpoint fast_sac.py wrote for this env, or start a new run")
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["final.pt", "incomplete.pt", "misfit.pt"]

    def out_of_memory(agent, state):
        raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB")

    # out of memory while loading is a RuntimeError too, but not a checkpoint that does not fit: it says so
    monkeypatch.setattr(fast_sac.FastSAC, "load_full_state", out_of_memory)
    monkeypatch.setattr(fast_sac, "free_memory", lambda device: 2**30)
    text = run_bad(["--resume", str(misfit), "--out", str(out), "--num-eval-envs", "2"], capsys)
    assert text == ("fast_sac.py: error: out of memory (CUDA out of memory. Tried to allocate 2.00 GiB); the replay "
                    "buffer (4 envs x 50000 steps) needs 0.0 GiB of the 1.0 GiB free on cpu; use fewer --num-envs")


def test_unknown_env_and_missing_env(tmp_path, capsys):
    out = tmp_path / "run"
    text = run_bad(["--env", "Pendulm-v1", "--out", str(out)], capsys)
    assert text.startswith("fast_sac.py: error: unknown env 'Pendulm-v1'. Did you mean: Pendulum-v1")
    assert not out.exists()
    assert run_bad([], capsys) == (
        "fast_sac.py: error: pass --env NAME (for example --env T1JoystickRough) or --resume CHECKPOINT"
    )
