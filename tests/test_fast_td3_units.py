"""Unit tests of fast_td3.py's pieces against references computed another way."""

import re

import numpy as np
import pytest
import torch

import fast_sac
import fast_td3
from fast_td3 import ExplorationNoise, ReplayBuffer, RunningNorm, project_distribution


def reference_projection(probs, rewards, bootstrap, discount, v_min, v_max):
    """Bellemare et al.'s C51 projection, one atom at a time, in float64."""
    batch, num_atoms = probs.shape
    delta = (v_max - v_min) / (num_atoms - 1)
    support = np.linspace(v_min, v_max, num_atoms)
    out = np.zeros((batch, num_atoms))
    for i in range(batch):
        for j in range(num_atoms):
            tz = np.clip(rewards[i] + bootstrap[i] * discount[i] * support[j], v_min, v_max)
            b = (tz - v_min) / delta
            lo, up = int(np.floor(b)), int(np.ceil(b))
            if lo == up:
                out[i, lo] += probs[i, j]
            else:
                out[i, lo] += probs[i, j] * (up - b)
                out[i, up] += probs[i, j] * (b - lo)
    return out


def project(probs, rewards, bootstrap, discount, v_min, v_max):
    as_t = lambda a: torch.as_tensor(np.asarray(a), dtype=torch.float32)
    support = torch.linspace(v_min, v_max, np.shape(probs)[-1])
    return project_distribution(as_t(probs), as_t(rewards), as_t(bootstrap), as_t(discount), support).numpy()


def random_probs(rng, batch, num_atoms):
    logits = rng.normal(size=(batch, num_atoms)) * 2
    return np.exp(logits) / np.exp(logits).sum(1, keepdims=True)


@pytest.mark.parametrize("num_atoms,v_min,v_max", [(51, -10.0, 10.0), (101, -250.0, 250.0), (2, -1.0, 1.0)])
def test_projection_matches_reference_on_random_targets(num_atoms, v_min, v_max):
    rng = np.random.default_rng(0)
    batch = 64
    probs = random_probs(rng, batch, num_atoms)
    rewards = rng.uniform(v_min * 0.3, v_max * 0.3, batch)
    bootstrap = (rng.uniform(size=batch) > 0.2).astype(float)
    discount = 0.99 ** rng.integers(1, 4, batch)
    ours = project(probs, rewards, bootstrap, discount, v_min, v_max)
    np.testing.assert_allclose(ours, reference_projection(probs, rewards, bootstrap, discount, v_min, v_max), atol=2e-5)
    np.testing.assert_allclose(ours.sum(1), 1.0, atol=1e-5)


def test_projection_of_one_target_per_critic_projects_each_alone():
    # [critics, batch, atoms] (the no-CDQ target): each critic's slice as if projected on its own
    rng = np.random.default_rng(2)
    num_atoms, v_min, v_max, batch = 21, -10.0, 10.0, 32
    probs = np.stack([random_probs(rng, batch, num_atoms) for _ in range(2)])
    rewards = rng.uniform(-4.0, 4.0, batch)
    bootstrap = (rng.uniform(size=batch) > 0.2).astype(float)
    discount = 0.99 ** rng.integers(1, 4, batch)
    both = project(probs, rewards, bootstrap, discount, v_min, v_max)
    assert both.shape == (2, batch, num_atoms)
    for critic in range(2):
        expected = reference_projection(probs[critic], rewards, bootstrap, discount, v_min, v_max)
        np.testing.assert_allclose(both[critic], expected, atol=2e-5)


def test_projection_edge_cases():
    num_atoms, v_min, v_max = 11, -5.0, 5.0  # support points at the integers
    rng = np.random.default_rng(1)
    probs = random_probs(rng, 6, num_atoms)
    # 0: every atom lands on a support point (reward 2, discount 1); 1: beyond v_max (clamped);
    # 2: below v_min; 3: terminal, reward exactly on a point; 4: exactly v_max; 5: exactly v_min
    rewards = np.array([2.0, 100.0, -100.0, 3.0, 5.0, -5.0])
    bootstrap = np.array([1.0, 1.0, 1.0, 0.0, 0.0, 0.0])
    discount = np.ones(6)
    ours = project(probs, rewards, bootstrap, discount, v_min, v_max)
    reference = reference_projection(probs, rewards, bootstrap, discount, v_min, v_max)
    np.testing.assert_allclose(ours, reference, atol=1e-6)
    np.testing.assert_allclose(ours.sum(1), 1.0, atol=1e-6)  # no mass lost when lower == upper
    np.testing.assert_allclose(ours[1, -1], 1.0, atol=1e-6)
    np.testing.assert_allclose(ours[2, 0], 1.0, atol=1e-6)
    np.testing.assert_allclose(ours[3, 8], 1.0, atol=1e-6)
    # shift by +2 atoms; atoms 8..10 pile onto v_max
    np.testing.assert_allclose(ours[0, 2:10], probs[0, 0:8], atol=1e-6)
    np.testing.assert_allclose(ours[0, 10], probs[0, 8:].sum(), atol=1e-6)


def make_buffer(num_envs, capacity, rewards, dones, time_outs):
    """Writes len(rewards) steps; obs of step t is t, its next (final) obs t + 0.5."""
    buffer = ReplayBuffer(num_envs, capacity, num_obs=1, num_critic_obs=1, num_actions=1, device="cpu")
    for t, (r, d, to) in enumerate(zip(rewards, dones, time_outs)):
        full = lambda v, dtype=torch.float32: torch.full((num_envs,), v, dtype=dtype)
        obs = full(float(t)).unsqueeze(1)
        buffer.extend(obs, obs, obs, full(r), full(d, torch.bool), full(to, torch.bool), obs + 0.5, obs + 0.5)
    return buffer


@pytest.mark.parametrize("module", [fast_td3, fast_sac])
def test_a_replay_buffer_too_big_for_the_gpu_stops_with_the_fix(module, monkeypatch):
    # bytes per transition counted from the tensors of a small CPU buffer, not from the formula
    small = module.ReplayBuffer(4, 8, num_obs=85, num_critic_obs=180, num_actions=23, device="cpu")
    per_transition = sum(t.nbytes for t in vars(small).values() if torch.is_tensor(t)) / (4 * 8)
    needed, free = 4096 * 10240 * per_transition, 60 * 2**30
    monkeypatch.setattr(torch.cuda, "mem_get_info", lambda device=None: (free, 80 * 2**30))
    with pytest.raises(module.ConfigError) as error:  # before any CUDA allocation (none exists here)
        module.ReplayBuffer(4096, 10240, num_obs=85, num_critic_obs=180, num_actions=23, device="cuda")
    assert str(error.value) == (
        f"the replay buffer (4096 envs x 10240 steps) needs {needed / 2**30:.1f} GiB but cuda has 60.0 GiB "
        f"free; lower --buffer-size to at most {int(10240 * free / needed)} or --num-envs to at most "
        f"{int(4096 * free / needed)}")


@pytest.mark.parametrize("module", [fast_td3, fast_sac])
def test_a_replay_buffer_too_big_for_host_memory_stops_with_the_fix(module):
    """On CPU the check reads the host's available memory; the allocation used to fail with torch's
    allocator traceback, or succeed overcommitted and be killed later."""
    with open("/proc/meminfo") as f:  # read here independently of the scripts' helper
        available = 1024 * int(next(line for line in f if line.startswith("MemAvailable:")).split()[1])
    per_transition = 4 * (2 * (3 + 3) + 1 + 1) + 2  # float32 obs, critic obs, next ones, action, reward; 2 flags
    # a thousand times what the host has, for 2 envs: each tensor alone is more than the kernel would
    # overcommit, so without the check torch fails at once (at twice, the zeroing is killed by the OOM killer)
    capacity = 1000 * available // (2 * per_transition)
    with pytest.raises(module.ConfigError) as error:
        module.ReplayBuffer(2, capacity, num_obs=3, num_critic_obs=3, num_actions=1, device="cpu")
    pattern = (rf"the replay buffer \(2 envs x {capacity} steps\) needs {2 * capacity * per_transition / 2**30:.1f} "
               rf"GiB but cpu has ([0-9.]+) GiB free; lower --buffer-size to at most ([0-9]+) or --num-envs to at "
               "most 0")
    match = re.fullmatch(pattern, str(error.value))
    assert match, str(error.value)
    assert float(match[1]) == pytest.approx(available / 2**30, rel=0.25)
    assert int(match[2]) == pytest.approx(capacity / 1000, rel=0.25)


def reference_n_step(rewards, dones, time_outs, start, n, gamma):
    total, k = 0.0, 0
    for k in range(n):
        total += gamma**k * rewards[start + k]
        if dones[start + k]:
            break
    last = start + k
    terminated = dones[last] and not time_outs[last]
    return total, 0.0 if terminated else 1.0, gamma ** (k + 1), last + 0.5


@pytest.mark.parametrize("n", [1, 3, 5])
def test_n_step_targets_stop_at_termination_and_truncation(n):
    gamma = 0.9
    rewards = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 11.0, 12.0]
    dones = [False, False, False, True, False, False, False, True, False, False, False, False]
    time_outs = [False] * 7 + [True] + [False] * 4  # step 3 terminates, step 7 is truncated
    buffer = make_buffer(2, 32, rewards, dones, time_outs)
    torch.manual_seed(0)
    batch = buffer.sample(4096, n, gamma)
    starts = batch["obs"][:, 0].long().numpy()
    assert set(starts) == set(range(len(rewards) - n + 1))  # every complete window, nothing past the end
    for i in range(len(starts)):
        ret, boot, disc, next_obs = reference_n_step(rewards, dones, time_outs, starts[i], n, gamma)
        assert batch["rewards"][i].item() == pytest.approx(ret, rel=1e-6)
        assert batch["bootstrap"][i].item() == boot
        assert batch["discount"][i].item() == pytest.approx(disc, rel=1e-6)
        assert batch["next_obs"][i, 0].item() == next_obs  # the final obs, not the next episode's first


def test_replay_ring_wraps_and_samples_only_live_windows():
    capacity, written, n = 5, 12, 2
    buffer = make_buffer(3, capacity, [float(t) for t in range(written)], [False] * written, [False] * written)
    torch.manual_seed(0)
    batch = buffer.sample(2000, n, 0.5)
    starts = set(batch["obs"][:, 0].long().tolist())
    # slots hold steps 7..11; a 2-step window must start at 7..10
    assert starts == set(range(written - capacity, written - n + 1))
    expected = batch["obs"][:, 0] + 0.5 * (batch["obs"][:, 0] + 1)
    torch.testing.assert_close(batch["rewards"], expected)
    assert batch["obs"].shape == (2000, 1) and batch["actions"].shape == (2000, 1)


@pytest.mark.parametrize("module", [fast_td3, fast_sac])
@pytest.mark.parametrize("written", [6, 13])  # the ring not yet full, and wrapped
def test_a_saved_replay_buffer_resumes_with_its_episodes_cut_at_the_stop(module, written, tmp_path):
    capacity, n, gamma, new_steps = 8, 3, 0.5, 3
    rewards = [float(t) for t in range(written)] + [100.0 + t for t in range(new_steps)]
    dones = [t in (2, 11) for t in range(written + new_steps)]  # terminations before the stop

    def extend(buffer, t):
        step = lambda v, dtype=torch.float32: torch.full((2,), v, dtype=dtype)
        obs = step(float(t)).unsqueeze(1)
        buffer.extend(obs, obs, obs, step(rewards[t]), step(dones[t], torch.bool), step(False, torch.bool),
                      obs + 0.5, obs + 0.5)

    before = module.ReplayBuffer(2, capacity, num_obs=1, num_critic_obs=1, num_actions=1, device="cpu")
    for t in range(written):
        extend(before, t)
    state = before.state_dict()
    # copies of the written slots only, not views of the rings (torch.save would write a view's whole ring)
    assert all(state[key].untyped_storage().nbytes() == state[key].nbytes for key in module.ReplayBuffer.FIELDS)
    torch.save(state, tmp_path / "step.buffer")
    after = module.ReplayBuffer(2, capacity, num_obs=1, num_critic_obs=1, num_actions=1, device="cpu")
    after.load_state_dict(torch.load(tmp_path / "step.buffer", weights_only=True, mmap=True))
    assert after.steps_written == written
    last_slot = (written - 1) % capacity
    for key in module.ReplayBuffer.FIELDS:
        restored, saved = getattr(after, key).clone(), getattr(before, key)
        if key == "dones":  # the stop ends each env's episode at its last stored step
            assert restored[:, last_slot].all()
            restored[:, last_slot] = saved[:, last_slot]
        assert torch.equal(restored, saved), key
    assert not after.terminations[:, last_slot].any()  # as a truncation: it bootstraps

    for t in range(written, written + new_steps):  # the resumed run's envs start new episodes
        extend(after, t)
    cut = [d or t == written - 1 for t, d in enumerate(dones)]
    time_outs = [t == written - 1 for t in range(len(dones))]
    torch.manual_seed(0)
    batch = after.sample(4000, n, gamma)
    starts = batch["obs"][:, 0].long().tolist()
    total = written + new_steps
    assert set(starts) == set(range(max(0, total - capacity), total - n + 1))
    for i, start in enumerate(starts):
        ret, boot, disc, next_obs = reference_n_step(rewards, cut, time_outs, start, n, gamma)
        assert batch["rewards"][i].item() == pytest.approx(ret, rel=1e-6)
        assert (batch["bootstrap"][i].item(), batch["next_obs"][i, 0].item()) == (boot, next_obs)
        assert batch["discount"][i].item() == pytest.approx(disc, rel=1e-6)

    other = module.ReplayBuffer(3, capacity, num_obs=1, num_critic_obs=1, num_actions=1, device="cpu")
    with pytest.raises(ValueError, match=rf"its obs has shape \(2, {min(written, capacity)}, 1\), this run's "
                                         rf"\(3, {min(written, capacity)}, 1\)"):
        other.load_state_dict(before.state_dict())


@pytest.mark.parametrize("module", [fast_td3, fast_sac])
def test_only_the_newest_replay_buffer_file_is_kept(module, tmp_path):
    buffer = module.ReplayBuffer(2, 8, num_obs=1, num_critic_obs=1, num_actions=1, device="cpu")
    (tmp_path / "step_2.pt").write_bytes(b"a checkpoint")
    (tmp_path / "step_2.buffer").write_bytes(b"an older buffer")
    (tmp_path / "step_3.buffer.tmp").write_bytes(b"a write cut short by a kill")
    module.save_replay_buffer(tmp_path / "step_4.pt", buffer)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["step_2.pt", "step_4.buffer"]
    assert torch.load(tmp_path / "step_4.buffer", weights_only=True)["steps_written"] == 0


def test_running_norm_matches_numpy():
    rng = np.random.default_rng(0)
    norm = RunningNorm(4)
    batches = [rng.normal(loc=i, scale=1 + i, size=(int(rng.integers(1, 50)), 4)) for i in range(6)]
    for b in batches:
        norm.update(torch.as_tensor(b, dtype=torch.float32))
    data = np.concatenate(batches)
    np.testing.assert_allclose(norm.mean.numpy(), data.mean(0), rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(norm.var.numpy(), data.var(0), rtol=1e-4)
    assert norm.count.item() == len(data)
    x = torch.as_tensor(data[:3], dtype=torch.float32)
    expected = (data[:3] - data.mean(0)) / (np.sqrt(data.var(0)) + norm.eps)
    np.testing.assert_allclose(norm(x).numpy(), expected, rtol=1e-4, atol=1e-4)


def test_noise_scale_redrawn_on_reset_and_only_there():
    torch.manual_seed(0)
    noise = ExplorationNoise(1000, 0.1, 0.4, "cpu")
    before = noise.scales.clone()
    assert before.shape == (1000, 1) and before.min() >= 0.1 and before.max() <= 0.4
    assert before.std() > 0.05  # spread over the range, not one shared value
    dones = torch.zeros(1000, dtype=torch.bool)
    dones[::3] = True
    noise.redraw(dones)
    changed = (noise.scales != before).squeeze(1)
    assert torch.equal(changed, dones)
    noise.redraw(torch.zeros(1000, dtype=torch.bool))
    assert torch.equal(noise.scales[~dones], before[~dones])
    actions = noise(torch.zeros(1000, 2))
    assert actions.abs().max() <= 1.0
    per_env_std = actions.std(1, keepdim=True)
    assert torch.corrcoef(torch.cat([per_env_std, noise.scales], 1).T)[0, 1] > 0.3


def small_args(**overrides):
    argv = ["--env", "Pendulum-v1", "--device", "cpu", "--num-envs", "4", "--batch-size", "64",
            "--actor-hidden-dims", "32", "32", "--critic-hidden-dims", "32", "32", "--num-atoms", "21"]
    for key, value in overrides.items():
        argv += [f"--{key.replace('_', '-')}", str(value)]
    return fast_td3.parse_args(argv)[0]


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


def test_checkpoint_round_trip_gives_identical_actions_and_losses(tmp_path):
    args = small_args()
    torch.manual_seed(0)
    agent = fast_td3.FastTD3(args, 3, 3, 1, "cpu")
    for seed in range(3):
        agent.obs_norm.update(random_batch(64, seed=seed)["obs"])
        agent.critic_obs_norm.update(random_batch(64, seed=seed)["critic_obs"])
        agent.update_critic(random_batch(64, seed=seed))
        agent.update_actor(random_batch(64, seed=seed))
        agent.soft_update(actor_too=False)
    path = tmp_path / "ckpt.pt"
    fast_td3.save_checkpoint(path, agent, args, {"iteration": 3, "env_steps": 3, "updates": 3, "wall_time_s": 1.0})

    checkpoint = fast_td3.load_checkpoint(path)
    restored = fast_td3.FastTD3(fast_td3.Args(**checkpoint["config"]), 3, 3, 1, "cpu")
    restored.load_full_state(checkpoint["agent"])
    obs = random_batch(16, seed=99)["obs"]
    assert torch.equal(agent.act(agent.obs_norm(obs)), restored.act(restored.obs_norm(obs)))
    assert restored.critic_optimizer.param_groups[0]["lr"].device == torch.device("cpu")
    for seed in (10, 11):  # the optimiser states must match too, or the second step would differ
        torch.manual_seed(seed)
        expected = agent.update_critic(random_batch(64, seed=seed))
        expected_actor = agent.update_actor(random_batch(64, seed=seed))
        torch.manual_seed(seed)
        got = restored.update_critic(random_batch(64, seed=seed))
        got_actor = restored.update_actor(random_batch(64, seed=seed))
        assert torch.equal(expected["critic_loss"], got["critic_loss"])
        assert torch.equal(expected_actor["actor_loss"], got_actor["actor_loss"])


def test_checkpoint_from_a_gpu_run_takes_this_devices_optimizer_flags():
    """A CUDA run saves capturable/fused AdamW groups; resumed on the CPU (or the other way round) the
    optimisers must keep this run's flags, which also decide where load_state_dict puts Adam's steps."""
    args = small_args()
    agent = fast_td3.FastTD3(args, 3, 3, 1, "cpu")
    agent.update_critic(random_batch(64))
    agent.update_actor(random_batch(64))
    state = agent.full_state()
    for name in ("critic_optimizer", "actor_optimizer"):
        for group in state[name]["param_groups"]:
            group.update(capturable=True, fused=True)  # as fast_td3.py writes them on CUDA
    restored = fast_td3.FastTD3(args, 3, 3, 1, "cpu")
    restored.load_full_state(state)
    for optimizer in (restored.critic_optimizer, restored.actor_optimizer):
        assert [(g["capturable"], g["fused"]) for g in optimizer.param_groups] == [(False, False)]
        assert all(s["step"].item() == 1 for s in optimizer.state.values())
    torch.manual_seed(5)
    expected = agent.update_critic(random_batch(64, seed=5))
    torch.manual_seed(5)
    assert torch.equal(restored.update_critic(random_batch(64, seed=5))["critic_loss"], expected["critic_loss"])


def test_cdq_target_uses_the_critic_with_the_smaller_value(monkeypatch):
    args = small_args(v_min=-1.0, v_max=1.0, num_atoms=3, tau=1.0)
    agent = fast_td3.FastTD3(args, 3, 3, 1, "cpu")
    # make the two target critics constant: critic 0 puts all mass on +1, critic 1 on -1
    with torch.no_grad():
        last = agent.target_critic.net[-1]
        last.weight.zero_()
        last.bias.copy_(torch.tensor([[[-50.0, -50.0, 50.0]], [[50.0, -50.0, -50.0]]]))
    batch = random_batch(8)
    batch["rewards"].zero_()
    batch["bootstrap"].fill_(1.0)
    batch["discount"].fill_(1.0)
    captured = {}
    original = fast_td3.project_distribution

    def spy(next_probs, *rest):
        captured["probs"] = next_probs
        captured["target"] = original(next_probs, *rest)
        return captured["target"]

    monkeypatch.setattr(fast_td3, "project_distribution", spy)
    agent.update_critic(batch)
    # CDQ: the target is critic 1's distribution (all mass on -1), the smaller expected value
    torch.testing.assert_close(captured["probs"].argmax(-1), torch.zeros(8, dtype=torch.long))
    agent.args.use_cdq = False
    # without CDQ each critic's own: critic 0 learns towards +1 and critic 1 towards -1 (as in the
    # report's code; the mean of the two would put half the mass on each end for both)
    agent.update_critic(batch)
    assert captured["target"].shape == (2, 8, 3)
    torch.testing.assert_close(captured["target"][0], torch.tensor([0.0, 0.0, 1.0]).expand(8, 3), atol=1e-4, rtol=0)
    torch.testing.assert_close(captured["target"][1], torch.tensor([1.0, 0.0, 0.0]).expand(8, 3), atol=1e-4, rtol=0)


@pytest.mark.parametrize("module", [fast_td3, fast_sac], ids=["fast_td3", "fast_sac"])
@pytest.mark.parametrize("in_features", [5, 8])  # 5 goes through the zero padding to 8, 8 does not
@pytest.mark.parametrize("shared", [True, False])
def test_ensemble_linear_is_independent_linear_layers(module, in_features, shared):
    torch.manual_seed(0)
    layer = module.EnsembleLinear(3, in_features, 4)
    x = torch.randn(*(() if shared else (3,)), 7, in_features, requires_grad=True)
    out = layer(x)
    assert out.shape == (3, 7, 4) and layer.weight.shape == (3, in_features, 4)
    members = [x if shared else x[m] for m in range(3)]
    reference = torch.stack([members[m] @ layer.weight[m] + layer.bias[m, 0] for m in range(3)])
    torch.testing.assert_close(out, reference)
    params = (x, layer.weight, layer.bias)
    grads = torch.autograd.grad(out.square().sum(), params)
    reference_grads = torch.autograd.grad(reference.square().sum(), params)
    for grad, reference_grad in zip(grads, reference_grads):
        assert grad.shape == reference_grad.shape
        torch.testing.assert_close(grad, reference_grad)


@pytest.mark.parametrize("module,agent_class", [(fast_td3, "FastTD3"), (fast_sac, "FastSAC")],
                         ids=["fast_td3", "fast_sac"])
def test_cdq_picks_the_lowest_of_any_number_of_critics(module, agent_class, monkeypatch):
    """The critic class takes num_critics; the target's clipped double Q must choose among all of
    them, as the actor loss's min does (it compared critics 0 and 1 only)."""
    argv = ["--env", "Pendulum-v1", "--device", "cpu", "--num-envs", "4", "--batch-size", "64", "--actor-hidden-dims",
            "32", "--critic-hidden-dims", "32", "--num-atoms", "3", "--v-min", "-1", "--v-max", "1"]
    args = module.parse_args(argv)[0]
    agent = getattr(module, agent_class)(args, 3, 3, 1, "cpu")
    three = (3, 1, [32], 3, -1.0, 1.0, 3)
    agent.critic, agent.target_critic = module.DistributionalTwinCritic(*three), module.DistributionalTwinCritic(*three)
    # target critic 0 puts all mass on 0, critic 1 on +1, critic 2 on -1: the lowest is the last
    with torch.no_grad():
        last = agent.target_critic.net[-1]
        last.weight.zero_()
        last.bias.copy_(torch.tensor([[[-50.0, 50.0, -50.0]], [[-50.0, -50.0, 50.0]], [[50.0, -50.0, -50.0]]]))
    captured = {}
    original = module.project_distribution

    def spy(next_probs, *rest):
        captured["probs"] = next_probs
        return original(next_probs, *rest)

    monkeypatch.setattr(module, "project_distribution", spy)
    agent.update_critic(random_batch(8))
    torch.testing.assert_close(captured["probs"], torch.tensor([1.0, 0.0, 0.0]).expand(8, 3), atol=1e-6, rtol=0)
