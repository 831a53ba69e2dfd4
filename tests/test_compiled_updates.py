"""The compile switch changes speed only: torch.compile'd updates (inductor, on CPU here) give the
eager losses, metrics and weights, step after step, for FastTD3 and FastSAC (PPO's update:
tests/test_ppo.py)."""

import pytest
import torch
import torch._inductor.config

import fast_sac
import fast_td3


def random_batch(batch_size, seed):
    g = torch.Generator().manual_seed(seed)
    return {
        "obs": torch.randn(batch_size, 3, generator=g),
        "critic_obs": torch.randn(batch_size, 3, generator=g),
        "actions": torch.rand(batch_size, 1, generator=g) * 2 - 1,
        "rewards": torch.randn(batch_size, generator=g),
        "next_obs": torch.randn(batch_size, 3, generator=g),
        "next_critic_obs": torch.randn(batch_size, 3, generator=g),
        "bootstrap": (torch.rand(batch_size, generator=g) > 0.1).float(),
        "discount": torch.full((batch_size,), 0.99),
    }


@pytest.mark.parametrize("module,agent_class", [(fast_td3, "FastTD3"), (fast_sac, "FastSAC")])
def test_compiled_updates_match_eager_ones(module, agent_class):
    args = module.parse_args(["--env", "Pendulum-v1", "--device", "cpu", "--num-envs", "4", "--batch-size", "64",
                              "--actor-hidden-dims", "32", "32", "--critic-hidden-dims", "32", "32",
                              "--num-atoms", "21"])[0]
    torch.manual_seed(0)
    eager = getattr(module, agent_class)(args, 3, 3, 1, "cpu")
    torch.manual_seed(0)
    compiled = getattr(module, agent_class)(args, 3, 3, 1, "cpu")
    update_critic, update_actor = torch.compile(compiled.update_critic), torch.compile(compiled.update_actor)
    # inductor draws its own random numbers unless told to call torch's, as eager code does
    with torch._inductor.config.patch(fallback_random=True):
        compare(eager, update_critic, update_actor)
    # Adam divides by sqrt(v): float rounding in tiny gradients moves a weight by a few % of one
    # step (lr 3e-4), so the weights agree to 1e-5 rather than bit for bit
    for p, q in zip(eager.parameters(), compiled.parameters()):
        torch.testing.assert_close(p, q, rtol=1e-4, atol=1e-5)


def compare(eager, update_critic, update_actor):
    for seed in range(3):
        batch = random_batch(64, seed)
        torch.manual_seed(seed)
        expected = {**eager.update_critic(batch), **eager.update_actor(batch)}
        torch.manual_seed(seed)
        got = {**update_critic(batch), **update_actor(batch)}
        for key, value in expected.items():
            torch.testing.assert_close(got[key], value, rtol=1e-5, atol=1e-5, msg=key)
