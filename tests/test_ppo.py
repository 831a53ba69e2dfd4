"""ppo_baseline.py: its pieces against references computed another way, the run directory and
resume, the hparams.yaml sections, and bad input stopping before anything is written."""

import csv
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

import ppo_baseline
from envs.gym_vec import GymVecEnv
from ppo_baseline import (
    PPO,
    adapt_learning_rate,
    check_types,
    clipped_surrogate_loss,
    compute_gae,
    gaussian_kl,
    gaussian_log_prob,
    load_layers,
    value_loss_fn,
)

REPO = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------------------------
# GAE
# ----------------------------------------------------------------------------------------------


def reference_gae(rewards, values, terminated, truncated, final_values, last_values, gamma, lam):
    """GAE one env and one step at a time, in float64, with the episode logic spelled out: the
    next state's value is 0 after a termination, V(final obs) after a truncation, else the next
    step's value (or the value after the rollout at its end); the lambda-recursion stops at
    every episode end."""
    steps, envs = rewards.shape
    advantages = np.zeros((steps, envs))
    for n in range(envs):
        running = 0.0
        for t in reversed(range(steps)):
            if terminated[t, n]:
                next_value, episode_goes_on = 0.0, False
            elif truncated[t, n]:
                next_value, episode_goes_on = final_values[t, n], False
            else:
                next_value = values[t + 1, n] if t + 1 < steps else last_values[n]
                episode_goes_on = True
            delta = rewards[t, n] + gamma * next_value - values[t, n]
            running = delta + gamma * lam * running if episode_goes_on else delta
            advantages[t, n] = running
    return advantages, advantages + values


def run_gae(rewards, values, terminated, truncated, final_values, last_values, gamma, lam):
    as_t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)
    dones = torch.as_tensor(terminated | truncated)
    advantages, returns = compute_gae(as_t(rewards), as_t(values), dones, torch.as_tensor(truncated),
                                      as_t(final_values), as_t(last_values), gamma, lam)
    return advantages.numpy(), returns.numpy()


@pytest.mark.parametrize("gamma,lam", [(0.99, 0.95), (0.97, 1.0), (0.9, 0.0)])
def test_gae_matches_reference_with_terminations_and_truncations_inside_the_rollout(gamma, lam):
    rng = np.random.default_rng(0)
    steps, envs = 12, 5
    rewards = rng.normal(size=(steps, envs))
    values = rng.normal(size=(steps, envs))
    final_values = rng.normal(size=(steps, envs)) * 10
    last_values = rng.normal(size=envs)
    terminated = np.zeros((steps, envs), dtype=bool)
    truncated = np.zeros((steps, envs), dtype=bool)
    terminated[[2, 7], [0, 0]] = True  # env 0: two terminations
    truncated[[4, 9], [1, 1]] = True  # env 1: two truncations
    terminated[3, 2], truncated[8, 2] = True, True  # env 2: one of each
    truncated[steps - 1, 3] = True  # env 3: truncated at the rollout's last step; env 4: no episode end
    ours = run_gae(rewards, values, terminated, truncated, final_values, last_values, gamma, lam)
    expected = reference_gae(rewards, values, terminated, truncated, final_values, last_values, gamma, lam)
    np.testing.assert_allclose(ours[0], expected[0], rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(ours[1], expected[1], rtol=1e-5, atol=1e-5)


def test_gae_bootstraps_truncation_from_the_final_value_and_never_a_termination():
    # one env, 3 steps, lambda 0: every advantage is its own TD error, checked by hand
    gamma = 0.5
    rewards = np.array([[1.0], [2.0], [3.0]])
    values = np.array([[10.0], [20.0], [30.0]])
    final_values = np.array([[100.0], [200.0], [300.0]])  # only step 1's (truncated) may count
    last_values = np.array([40.0])
    terminated = np.array([[True], [False], [False]])
    truncated = np.array([[False], [True], [False]])
    advantages, returns = run_gae(rewards, values, terminated, truncated, final_values, last_values, gamma, 0.0)
    np.testing.assert_allclose(advantages[:, 0], [1 - 10, 2 + 0.5 * 200 - 20, 3 + 0.5 * 40 - 30])
    np.testing.assert_allclose(returns[:, 0], [1, 2 + 0.5 * 200, 3 + 0.5 * 40])
    # lambda 1: returns are discounted sums that stop at each episode end
    _, returns = run_gae(rewards, values, terminated, truncated, final_values, last_values, gamma, 1.0)
    np.testing.assert_allclose(returns[:, 0], [1, 2 + 0.5 * 200, 3 + 0.5 * 40])
    # the final values of steps that did not time out are never read
    _, garbage = run_gae(rewards, values, terminated, truncated, final_values * [[1e6], [1], [1e6]], last_values,
                         gamma, 1.0)
    np.testing.assert_allclose(garbage, returns)


# ----------------------------------------------------------------------------------------------
# The losses, the Gaussian, the adaptive learning rate
# ----------------------------------------------------------------------------------------------


def test_clipped_objective_has_zero_gradient_exactly_outside_the_clip_range():
    eps = 0.2
    # ratio, advantage: clipped (1.5, +), (0.5, -); not clipped: the pessimistic side (1.5, -), (0.5, +),
    # and inside the range (1.1, +), (0.9, -), (1.1, -), (0.9, +)
    ratios = torch.tensor([1.5, 0.5, 1.5, 0.5, 1.1, 0.9, 1.1, 0.9], dtype=torch.float64)
    advantages = torch.tensor([1.0, -1.0, -1.0, 1.0, 2.0, -2.0, -0.5, 0.5], dtype=torch.float64)
    old_log_probs = torch.randn(8, dtype=torch.float64)
    log_probs = (old_log_probs + ratios.log()).requires_grad_(True)
    loss, clip_fraction = clipped_surrogate_loss(log_probs, old_log_probs, advantages, eps)
    loss.backward()
    grad = log_probs.grad
    assert torch.equal(grad[:2], torch.zeros(2, dtype=torch.float64))
    # d/d log_prob of -A * ratio / batch is -A * ratio / batch
    torch.testing.assert_close(grad[2:], -advantages[2:] * ratios[2:] / 8)
    assert (grad[2:] != 0).all()
    assert clip_fraction.item() == pytest.approx(4 / 8)  # ratio outside [0.8, 1.2], either sign of A
    # the loss value: mean of max(-A r, -A clip(r))
    expected = torch.maximum(-advantages * ratios, -advantages * ratios.clamp(1 - eps, 1 + eps)).mean()
    torch.testing.assert_close(loss.detach(), expected)


def test_value_loss_clipping_is_pessimistic():
    values = torch.tensor([2.0, 0.5, 0.0], requires_grad=True)
    old_values = torch.tensor([0.0, 0.0, 0.0])
    returns = torch.tensor([0.0, 1.0, 1.0])
    # sample 0: moved 2 away from the return: unclipped loss 4 > clipped (0.2)^2; sample 1: clipped
    # prediction 0.2 is worse (0.64) than unclipped (0.25); sample 2: clipped equals unclipped
    loss = value_loss_fn(values, old_values, returns, 0.2, clip=True)
    torch.testing.assert_close(loss, torch.tensor((4.0 + 0.64 + 1.0) / 3))
    loss.backward()
    # sample 1 takes the clipped branch, whose gradient w.r.t. values is zero
    torch.testing.assert_close(values.grad, torch.tensor([2 * 2.0 / 3, 0.0, 2 * -1.0 / 3]))
    assert value_loss_fn(values, old_values, returns, 0.2, clip=False).item() == pytest.approx((4 + 0.25 + 1) / 3)


def test_gaussian_log_prob_and_kl_match_torch_distributions():
    torch.manual_seed(0)
    mean, old_mean = torch.randn(7, 3), torch.randn(7, 3)
    log_std, old_log_std = torch.randn(3) * 0.5, torch.randn(3) * 0.5
    actions = torch.randn(7, 3) * 2
    new = torch.distributions.Normal(mean, log_std.exp())
    old = torch.distributions.Normal(old_mean, old_log_std.exp())
    torch.testing.assert_close(gaussian_log_prob(actions, mean, log_std), new.log_prob(actions).sum(-1))
    torch.testing.assert_close(gaussian_kl(old_mean, old_log_std, mean, log_std),
                               torch.distributions.kl_divergence(old, new).sum(-1))


@pytest.mark.parametrize(
    "lr,kl,expected",
    [
        (1e-3, 0.05, 1e-3 / 1.5),  # kl > 2 desired: down
        (1.2e-5, 0.05, 1e-5),  # ... but not below min_lr
        (1e-3, 0.001, 1.5e-3),  # kl < desired / 2: up
        (8e-3, 0.001, 1e-2),  # ... but not above max_lr
        (1e-3, 0.0, 1e-3),  # kl exactly 0 (nothing learned yet): unchanged
        (1e-3, 0.01, 1e-3),  # in the band: unchanged
    ],
)
def test_adaptive_learning_rate_rule(lr, kl, expected):
    lr_tensor = torch.tensor(lr)
    adapt_learning_rate(lr_tensor, torch.tensor(kl), desired_kl=0.01, min_lr=1e-5, max_lr=1e-2)
    assert lr_tensor.item() == pytest.approx(expected, rel=1e-6)


def make_agent(**overrides):
    config = check_types({**load_layers("Pendulum-v1", "gymnasium"), "env": "Pendulum-v1"}, "hparams.yaml")
    config.update(actor_hidden_dims=(16,), critic_hidden_dims=(16,), **overrides)
    return PPO(ppo_baseline.Args(**config), num_obs=3, num_critic_obs=5, num_actions=2, device="cpu")


def test_checkpoint_from_a_gpu_run_takes_this_devices_optimizer_flags():
    """A CUDA run saves a capturable/fused Adam group; resumed on the CPU (or the other way round) the
    optimiser must keep this run's flags, which also decide where load_state_dict puts Adam's steps."""
    agent = make_agent()
    state = agent.full_state()
    for group in state["optimizer"]["param_groups"]:
        group.update(capturable=True, fused=True)  # as ppo_baseline.py writes it on CUDA
    restored = make_agent()
    restored.load_full_state(state)
    assert [(g["capturable"], g["fused"]) for g in restored.optimizer.param_groups] == [(False, False)]


@pytest.mark.parametrize("saved_lr, expected", [(1e-4, 1e-3), (5e-2, 1e-2), (4e-3, 4e-3)])
def test_a_resumed_adaptive_rate_starts_inside_this_runs_bounds(saved_lr, expected):
    """--min-lr/--max-lr may change on resume, and the rule keeps a rate outside them while the KL is on
    target; inside them the checkpoint's rate carries on, not this run's --learning-rate."""
    state = make_agent(schedule="adaptive").full_state()
    state["optimizer"]["param_groups"][0]["lr"] = torch.tensor(saved_lr)
    restored = make_agent(schedule="adaptive", learning_rate=5e-3, min_lr=1e-3, max_lr=1e-2)
    restored.load_full_state(state)
    assert restored.lr.item() == pytest.approx(expected, rel=1e-6)


def test_bf16_autocast_rounds_only_the_hidden_layers():
    """Under --amp the values and action means come from an fp32 last layer: a bf16 one would put them
    on bf16's grid (steps of 2**-7 near a value of 1.5), which the ratios, the KL and GAE read."""
    torch.manual_seed(0)
    agent = make_agent()
    obs, critic_obs = torch.randn(256, 3), torch.randn(256, 5)
    with torch.no_grad():
        agent.critic.net[-1].bias.fill_(1.5)
        for net, inputs, output in ((agent.critic.net, critic_obs, agent.critic), (agent.actor.net, obs, agent.actor)):
            with torch.autocast("cpu", dtype=torch.bfloat16):
                hidden = net[:-1](inputs)
                got = output(inputs)
            assert hidden.dtype == torch.bfloat16 and got.dtype == torch.float32
            head = net[-1]
            expected = hidden.double() @ head.weight.double().T + head.bias.double()
            torch.testing.assert_close(got.double(), expected.reshape(got.shape), rtol=0, atol=1e-6)


def test_batched_rollout_scoring_equals_step_by_step():
    torch.manual_seed(0)
    agent = make_agent()
    agent.critic_obs_norm.update(torch.randn(50, 5) * 3 + 1)  # a non-trivial normaliser
    steps, envs = 4, 3
    critic_obs, final_critic_obs = torch.randn(steps, envs, 5), torch.randn(steps, envs, 5)
    last_critic_obs, means = torch.randn(envs, 5), torch.randn(steps, envs, 2)
    actions = means + torch.randn(steps, envs, 2)
    log_std = torch.tensor([0.3, -0.2])
    values, final_values, last_values, log_probs = agent.score_rollout(
        critic_obs, final_critic_obs, last_critic_obs, actions, means, log_std)
    value = lambda x: agent.critic(agent.critic_obs_norm(x)).detach()
    for t in range(steps):
        torch.testing.assert_close(values[t], value(critic_obs[t]))
        torch.testing.assert_close(final_values[t], value(final_critic_obs[t]))
        torch.testing.assert_close(log_probs[t], gaussian_log_prob(actions[t], means[t], log_std))
    torch.testing.assert_close(last_values, value(last_critic_obs))


def test_update_starts_at_ratio_one_and_adapts_the_learning_rate():
    torch.manual_seed(0)
    agent = make_agent(schedule="adaptive", learning_rate=1e-3, clip_value_loss=True)
    obs, critic_obs = torch.randn(64, 3), torch.randn(64, 5)
    actions, means = agent.explore(obs)
    log_std = agent.actor.log_std.detach().clone()
    batch = {"obs": obs, "critic_obs": critic_obs, "actions": actions, "means": means,
             "log_probs": gaussian_log_prob(actions, means, log_std), "values": agent.critic(critic_obs).detach(),
             "advantages": torch.randn(64), "returns": torch.randn(64), "old_log_std": log_std}
    metrics = agent.update(batch)
    # the first update sees the rollout's own policy: ratio 1, nothing clipped, KL 0 (lr left alone)
    assert metrics["clip_fraction"].item() == 0.0 and metrics["kl"].item() == pytest.approx(0.0, abs=1e-6)
    # a policy far from the rollout's: the KL is large, the learning rate comes down before the step
    batch["means"] = means + 3.0
    metrics = agent.update(batch)
    assert metrics["kl"].item() > 0.02
    assert agent.lr.item() == pytest.approx(1e-3 / 1.5)


# ----------------------------------------------------------------------------------------------
# hparams.yaml
# ----------------------------------------------------------------------------------------------


def test_every_ppo_section_of_hparams_yaml_resolves():
    spec = yaml.safe_load((REPO / "hparams.yaml").read_text())
    for suite in spec["suites"]:
        for task in [""] + list(spec["tasks"]):
            check_types({**load_layers(task, suite), "env": task or "x"}, f"{suite}/{task}")


def test_playground_humanoid_joystick_uses_playgrounds_brax_ppo_settings():
    for task in ("T1JoystickFlatTerrain", "T1JoystickRoughTerrain", "G1JoystickFlatTerrain", "G1JoystickRoughTerrain"):
        config = load_layers(task, "playground")
        expected = dict(num_envs=8192, num_steps_per_env=20, num_minibatches=32, num_epochs=4, gamma=0.97,
                        gae_lambda=0.95, learning_rate=3e-4, schedule="fixed", ent_coef=0.005, clip_coef=0.2,
                        max_grad_norm=1.0, reward_scale=1.0, obs_normalization=True, total_steps=200_000_000,
                        actor_hidden_dims=[512, 256, 128], critic_hidden_dims=[512, 256, 128])
        assert {k: config[k] for k in expected} == expected, task
    assert load_layers("HalfCheetah-v5", "gymnasium")["schedule"] == "adaptive"  # rsl_rl's defaults elsewhere


# ----------------------------------------------------------------------------------------------
# The command line: run directory, resume, bad input
# ----------------------------------------------------------------------------------------------

# --num-workers 1: the envs step in this process (worker processes take seconds to start; tests/test_gym_vec.py
# shows they give the same data)
TINY = ["--device", "cpu", "--num-envs", "2", "--num-eval-envs", "1", "--num-steps-per-env", "16",
        "--num-minibatches", "2", "--num-epochs", "2", "--actor-hidden-dims", "16", "--critic-hidden-dims", "16",
        "--num-workers", "1"]


def read_rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_run_writes_metrics_and_checkpoint_then_resumes(tmp_path, monkeypatch):
    seen = []
    step = GymVecEnv.step
    monkeypatch.setattr(GymVecEnv, "step", lambda self, actions: (seen.append(actions.clone()), step(self, actions))[1])
    out = tmp_path / "run"
    ppo_baseline.main(["--env", "Pendulum-v1", "--total-steps", "320", "--out", str(out), "--log-interval", "2",
                       "--eval-interval", "5", *TINY])
    rows = read_rows(out / "metrics.csv")
    # 32 env steps per iteration (2 envs x 16 steps); rows every 2 iterations and at the evaluation (5)
    assert [int(r["env_steps"]) for r in rows] == [64, 128, 160, 192, 256, 320]
    for key in ("wall_time_s", "eval_return", "policy_loss", "value_loss", "entropy", "kl", "clip_fraction",
                "learning_rate", "env_steps_per_s", "action_std"):
        assert key in rows[0]
    assert float(rows[2]["eval_return"]) < 0 and float(rows[-1]["eval_return"]) < 0  # real Pendulum evaluations
    assert (out / "config.yaml").exists() and list(out.glob("events.out.tfevents.*"))
    final = torch.load(out / "checkpoints" / "final.pt", weights_only=False)
    assert final["counters"]["iteration"] == 10 and final["config"]["total_steps"] == 320
    assert final["counters"]["updates"] == 10 * 2 * 2  # epochs x minibatches per iteration
    assert final["agent"]["modules"]["obs_norm.count"].item() == 320  # every rollout observation, once
    # the env got clamped actions, and the Gaussian (init std 1) did sample beyond [-1, 1]
    actions = torch.cat(seen)
    assert actions.abs().max().item() == 1.0

    # continue to 480 steps in the same run directory
    ppo_baseline.main(["--resume", str(out / "checkpoints" / "final.pt"), "--total-steps", "480"])
    rows = read_rows(out / "metrics.csv")
    assert [int(r["env_steps"]) for r in rows] == [64, 128, 160, 192, 256, 320, 384, 448, 480]
    assert float(rows[-1]["wall_time_s"]) > float(rows[5]["wall_time_s"])  # clock carried over
    resumed = torch.load(out / "checkpoints" / "final.pt", weights_only=False)
    assert resumed["counters"]["iteration"] == 15 and resumed["counters"]["updates"] == 15 * 4
    assert resumed["config"]["num_steps_per_env"] == 16  # the checkpoint's config, not hparams.yaml's
    assert resumed["agent"]["modules"]["obs_norm.count"].item() == 480  # the normaliser was restored

    # a checkpoint written before a field existed resumes with hparams.yaml's value for its env
    del final["config"]["num_epochs"]
    torch.save(final, out / "checkpoints" / "older.pt")
    args, _ = ppo_baseline.parse_args(["--resume", str(out / "checkpoints" / "older.pt")])
    assert args.num_epochs == 10 and args.num_minibatches == 2  # hparams.yaml for Pendulum-v1; the checkpoint

    # adaptive bounds that leave out the first run's --learning-rate (1e-3): a fresh run would be refused
    # (test_impossible_values_stop_before_anything_is_written), a resumed one carries its checkpoint's rate into them
    ppo_baseline.main(["--resume", str(out / "checkpoints" / "final.pt"), "--total-steps", "544",
                       "--min-lr", "2e-3", "--max-lr", "4e-3"])
    rows = read_rows(out / "metrics.csv")
    lowest, highest = torch.tensor([2e-3, 4e-3]).tolist()  # the bounds as the float32 rate holds them
    assert int(rows[-1]["env_steps"]) == 544 and lowest <= float(rows[-1]["learning_rate"]) <= highest


def run_bad(argv, capsys):
    with pytest.raises(SystemExit) as exit_info:
        ppo_baseline.main(argv)
    captured = capsys.readouterr()
    code = exit_info.value.code
    return code if isinstance(code, str) else captured.err


def test_the_adaptive_schedules_bounds_are_not_asked_of_the_others():
    for schedule in ("fixed", "linear"):  # neither reads them: a --min-lr 0 left from a sweep is no error
        args, _ = ppo_baseline.parse_args(["--env", "Pendulum-v1", "--schedule", schedule, "--min-lr", "0",
                                           "--max-lr", "1e-6"])
        assert (args.schedule, args.min_lr, args.max_lr) == (schedule, 0.0, 1e-6)


@pytest.mark.parametrize(
    "extra,message",
    [
        (["--num-envs", "0"], "--num-envs must be positive, got 0"),
        (["--total-steps", "100"], "--total-steps 100 must cover at least one rollout "
                                   "(num_envs x num_steps_per_env = 128)"),
        # a minibatch of one transition made every weight NaN (its advantages' std)
        (["--num-minibatches", "100"], "--num-minibatches must be between 1 and 64: each minibatch needs at least 2 "
                                       "of the rollout's 128 transitions"),
        (["--seed", "-1"], "--seed must be in [0, 2**32), got -1"),
        (["--num-envs", "1", "--num-steps-per-env", "1", "--total-steps", "1"],
         "a rollout needs at least 2 transitions (num_envs x num_steps_per_env = 1)"),
        (["--episode-length", "0"], "--episode-length must be positive (or unset for the task's own), got 0"),
        (["--schedule", "adaptive", "--learning-rate", "0.1"],
         "--learning-rate 0.1 must lie in [--min-lr, --max-lr] = [1e-05, 0.01] for the adaptive schedule"),
        (["--schedule", "adaptive", "--min-lr", "0"], "need 0 < --min-lr (0.0) <= --max-lr (0.01) for the adaptive "
                                                     "schedule"),
        (["--eval-interval", "5000", "--render-interval", "3000"],
         "--render-interval 3000 must be a multiple of --eval-interval 5000: videos are recorded at evaluations"),
        (["--gae-lambda", "1.5"], "--gae-lambda must be in [0, 1], got 1.5"),
        (["--ent-coef", "nan"], "--ent-coef must be a finite number, got nan"),
        (["--init-noise-std", "inf"], "--init-noise-std must be a finite number, got inf"),
        (["--max-wall-time-s", "-1"], "--max-wall-time-s must be >= 0 (0: no limit), got -1.0"),
        (["--domain-randomization"], "--domain-randomization True is not supported by gymnasium envs"),
        (["--num-workers", "3"], "--num-workers 3 does not divide --num-envs 4 (every worker steps the same number"),
    ],
)
def test_impossible_values_stop_before_anything_is_written(tmp_path, capsys, extra, message):
    out = tmp_path / "run"
    text = run_bad(["--env", "Pendulum-v1", "--num-envs", "4", "--num-steps-per-env", "32", "--out", str(out),
                    *extra], capsys)
    assert text.startswith("ppo_baseline.py: error: ")
    assert message in text
    assert not out.exists()


def test_unknown_env_and_flags_are_named(tmp_path, capsys):
    out = tmp_path / "run"
    text = run_bad(["--env", "Pendulm-v1", "--out", str(out)], capsys)
    assert text.startswith("ppo_baseline.py: error: unknown env 'Pendulm-v1'. Did you mean: Pendulum-v1")
    text = run_bad(["--env", "Pendulum-v1", "--num-epoch", "4", "--out", str(out)], capsys)
    assert "Unrecognized options: --num-epoch" in text and "--num-epochs" in text
    text = run_bad(["--env", "Pendulum-v1", "--schedule", "cosine", "--out", str(out)], capsys)
    assert "--schedule" in text and "cosine" in text
    assert not out.exists()
    assert run_bad([], capsys) == (
        "ppo_baseline.py: error: pass --env NAME (for example --env T1JoystickRough) or --resume CHECKPOINT"
    )


def test_bad_hparams_file_entries_are_named(tmp_path, capsys, monkeypatch):
    out = tmp_path / "run"
    bad = tmp_path / "hparams.yaml"
    original = (REPO / "hparams.yaml").read_text()
    anchor = "    num_steps_per_env: 24\n"
    assert original.count(anchor) == 1
    monkeypatch.setattr(ppo_baseline, "HPARAMS_PATH", bad)
    bad.write_text(original.replace(anchor, anchor + "    num_step_per_env: 3\n"))
    text = run_bad(["--env", "Pendulum-v1", "--out", str(out)], capsys)
    assert text == ("ppo_baseline.py: error: hparams.yaml: defaults.ppo has unknown keys ['num_step_per_env']; "
                    "remove them")
    bad.write_text(original.replace(anchor, "    num_steps_per_env: many\n"))
    text = run_bad(["--env", "HalfCheetah-v5", "--out", str(out)], capsys)
    assert text == "ppo_baseline.py: error: hparams.yaml: num_steps_per_env must be <class 'int'>, got 'many'"
    assert not out.exists()


def test_bad_checkpoints_and_changed_architecture_are_refused(tmp_path, capsys):
    bad = tmp_path / "final.pt"
    bad.write_bytes(b"not a checkpoint at all")
    text = run_bad(["--resume", str(bad)], capsys)
    assert text == (f"ppo_baseline.py: error: {bad} is not a readable ppo_baseline.py checkpoint; pass a "
                    "checkpoints/*.pt written by ppo_baseline.py")
    assert bad.read_bytes() == b"not a checkpoint at all"
    other = tmp_path / "td3.pt"
    torch.save({"algorithm": "fast_td3", "config": {}}, other)
    text = run_bad(["--resume", str(other)], capsys)
    assert text == (f"ppo_baseline.py: error: {other} was written by fast_td3.py, not ppo_baseline.py; "
                    f"resume it with python fast_td3.py --resume {other}")
    torch.save([{"algorithm": "ppo"}], other)  # a torch file, but not a checkpoint dict
    text = run_bad(["--resume", str(other)], capsys)
    assert text == (f"ppo_baseline.py: error: {other} is not a ppo_baseline.py checkpoint; "
                    "pass a file from <run>/checkpoints/")
    # a real checkpoint, resumed with a different network: refused before the run directory is touched
    config = check_types({**load_layers("Pendulum-v1", "gymnasium"), "env": "Pendulum-v1"}, "hparams.yaml")
    config.update(actor_hidden_dims=(16,), critic_hidden_dims=(16,))
    args = ppo_baseline.Args(**config)
    agent = PPO(args, 3, 3, 1, "cpu")
    run_dir = tmp_path / "run"
    ppo_baseline.save_checkpoint(run_dir / "checkpoints" / "final.pt", agent, args, {"iteration": 1})
    text = run_bad(["--resume", str(run_dir / "checkpoints" / "final.pt"), "--actor-hidden-dims", "32"], capsys)
    assert text == ("ppo_baseline.py: error: --actor-hidden-dims cannot change on resume (the checkpoint has "
                    "--actor-hidden-dims 16); start a new run instead")
    text = run_bad(["--resume", str(run_dir / "checkpoints" / "final.pt"), "--env", "HalfCheetah-v5"], capsys)
    assert text == ("ppo_baseline.py: error: --env cannot change on resume (the checkpoint has --env Pendulum-v1); "
                    "start a new run instead")
    assert sorted(p.name for p in run_dir.rglob("*")) == ["checkpoints", "final.pt"]


def test_incomplete_or_misfitting_checkpoint_is_refused_and_left_alone(tmp_path, capsys, monkeypatch):
    config = check_types({**load_layers("Pendulum-v1", "gymnasium"), "env": "Pendulum-v1"}, "hparams.yaml")
    config.update(actor_hidden_dims=(16,), critic_hidden_dims=(16,), device="cpu", num_envs=2, num_eval_envs=1)
    args = ppo_baseline.Args(**config)
    misfit = tmp_path / "misfit.pt"
    # networks for a 4-dimensional observation (Pendulum's has 3): only the agent built for the env finds it
    ppo_baseline.save_checkpoint(misfit, PPO(args, 4, 4, 1, "cpu"), args, {"iteration": 1})
    incomplete = tmp_path / "incomplete.pt"
    torch.save({key: value for key, value in torch.load(misfit, weights_only=False).items() if key != "rng"},
               incomplete)
    out = tmp_path / "resumed"
    text = run_bad(["--resume", str(incomplete), "--out", str(out)], capsys)
    assert text == (f"ppo_baseline.py: error: {incomplete} is not a complete ppo_baseline.py checkpoint (no rng); "
                    "pass a file from <run>/checkpoints/")
    # the layout, down to the counter a resume of final.pt reads first (it gave KeyError: 'iteration')
    no_iteration = torch.load(misfit, weights_only=False)
    del no_iteration["counters"]["iteration"]
    final = tmp_path / "final.pt"
    torch.save(no_iteration, final)
    text = run_bad(["--resume", str(final), "--out", str(out)], capsys)
    assert text == (f"ppo_baseline.py: error: {final} is not a complete ppo_baseline.py checkpoint "
                    "(no counters.iteration); pass a file from <run>/checkpoints/")
    text = run_bad(["--resume", str(misfit), "--out", str(out)], capsys)
    assert text.startswith(f"ppo_baseline.py: error: checkpoint {misfit} does not load into Pendulum-v1's agent "
                           "(Error(s) in loading state_dict for PPO: size mismatch for ")
    assert text.endswith("); resume a checkpoint ppo_baseline.py wrote for this env, or start a new run")
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["final.pt", "incomplete.pt", "misfit.pt"]

    def out_of_memory(agent, state):
        raise torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 2.00 GiB")

    # out of memory while loading is a RuntimeError too, but not a checkpoint that does not fit: it says so
    monkeypatch.setattr(ppo_baseline.PPO, "load_full_state", out_of_memory)
    text = run_bad(["--resume", str(misfit), "--out", str(out)], capsys)
    assert text == ("ppo_baseline.py: error: out of memory (CUDA out of memory. Tried to allocate 2.00 GiB); "
                    "use fewer --num-envs")
    assert not out.exists()


def test_env_that_cannot_be_built_stops_before_anything_is_written(tmp_path, capsys, monkeypatch):
    def refuse(name, *args, **kwargs):
        raise ppo_baseline.EnvError(f"this task needs MuJoCo Menagerie's model for {name}")

    monkeypatch.setattr(ppo_baseline, "make_env", refuse)
    out = tmp_path / "run"
    text = run_bad(["--env", "Pendulum-v1", "--out", str(out), *TINY], capsys)
    assert text == "ppo_baseline.py: error: this task needs MuJoCo Menagerie's model for Pendulum-v1"
    assert not out.exists()


def test_compiled_update_matches_the_eager_one():
    """torch.compile'd PPO updates (inductor on CPU) give the eager losses, KL and adapted learning
    rate: the adaptive schedule's rule must be tensor arithmetic, not a Python branch on the KL."""
    torch.manual_seed(0)
    eager = make_agent(schedule="adaptive", learning_rate=1e-3)
    torch.manual_seed(0)
    compiled = make_agent(schedule="adaptive", learning_rate=1e-3)
    update = torch.compile(compiled.update)
    g = torch.Generator().manual_seed(1)
    obs, critic_obs = torch.randn(64, 3, generator=g), torch.randn(64, 5, generator=g)
    means = torch.randn(64, 2, generator=g)
    actions = means + torch.randn(64, 2, generator=g)
    log_std = eager.actor.log_std.detach().clone()
    for shift in (0.0, 3.0, 0.0):  # ratio 1, then a far policy (lr down), then back
        batch = {"obs": obs, "critic_obs": critic_obs, "actions": actions, "means": means + shift,
                 "log_probs": gaussian_log_prob(actions, means + shift, log_std),
                 "values": torch.randn(64, generator=g), "advantages": torch.randn(64, generator=g),
                 "returns": torch.randn(64, generator=g), "old_log_std": log_std}
        expected, got = eager.update(batch), update(batch)
        for key, value in expected.items():
            torch.testing.assert_close(got[key], value, rtol=1e-5, atol=1e-5, msg=key)
        torch.testing.assert_close(compiled.lr, eager.lr)
    assert eager.lr.item() != pytest.approx(1e-3)  # the schedule did act
