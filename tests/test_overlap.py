"""--overlap (fast_td3.py, fast_sac.py) runs each iteration's updates before its env step, so they
learn from the replay buffer as it was before that step. Checked, bit for bit on the CPU, against a
run with it off whose every insert is held back by one iteration: the two runs must take the same
actions, store the same transitions and end with the same networks and optimiser states."""

import pytest
import torch

import fast_sac
import fast_td3

MODULES = [pytest.param(fast_td3, id="fast_td3"), pytest.param(fast_sac, id="fast_sac")]
BUFFERS = {module: module.ReplayBuffer for module in (fast_td3, fast_sac)}  # before any test patches them

TINY = ["--env", "Pendulum-v1", "--device", "cpu", "--seed", "3", "--num-envs", "2", "--num-workers", "1",
        "--num-eval-envs", "1", "--total-steps", "60", "--batch-size", "16", "--buffer-size", "100",
        "--learning-starts", "2", "--num-updates", "2", "--actor-hidden-dims", "8", "--critic-hidden-dims", "8",
        "--num-atoms", "11", "--v-min", "-100", "--v-max", "0", "--eval-interval", "0", "--log-interval", "0",
        "--save-interval", "0", "--save-buffer", "always"]


def run(tmp_path, monkeypatch, module, name, overlap, held_back=False):
    """Trains TINY; returns the final checkpoint, its replay buffer and, per sample() call, how many
    steps of each env the buffer held."""
    seen = []

    class Recorded(BUFFERS[module]):
        pending = None

        def extend(self, *transition):
            if not held_back:
                return super().extend(*transition)
            # each insert lands one iteration late, just before the next one: what --overlap promises
            if self.pending is not None:
                super().extend(*self.pending)
            self.pending = [tensor.clone() for tensor in transition]

        def sample(self, *args, **kwargs):
            seen.append(self.steps_written)
            return super().sample(*args, **kwargs)

    monkeypatch.setattr(module, "ReplayBuffer", Recorded)
    out = tmp_path / name
    module.main([*TINY, "--overlap" if overlap else "--no-overlap", "--out", str(out)])
    checkpoint = torch.load(out / "checkpoints" / "final.pt", weights_only=False)
    buffer = torch.load(out / "checkpoints" / "final.buffer", weights_only=False)
    return checkpoint, buffer, seen


def assert_same_tensors(ours, reference, where=""):
    if isinstance(ours, dict):
        assert ours.keys() == reference.keys(), where
        for key in ours:
            assert_same_tensors(ours[key], reference[key], f"{where}/{key}")
    elif isinstance(ours, (list, tuple)):
        assert len(ours) == len(reference), where
        for index, (a, b) in enumerate(zip(ours, reference)):
            assert_same_tensors(a, b, f"{where}/{index}")
    elif isinstance(ours, torch.Tensor):
        assert torch.equal(ours, reference), where
    else:
        assert ours == reference, where


@pytest.mark.parametrize("module", MODULES)
def test_overlap_is_the_serial_run_with_each_insert_one_set_of_updates_later(tmp_path, monkeypatch, module):
    overlapped, overlapped_buffer, overlapped_seen = run(tmp_path, monkeypatch, module, "on", overlap=True)
    reference, reference_buffer, reference_seen = run(tmp_path, monkeypatch, module, "held", False, held_back=True)
    serial, _, serial_seen = run(tmp_path, monkeypatch, module, "off", overlap=False)

    iterations = 30
    # updates from iteration learning_starts (2) on, num_updates (2) each: with the overlap the updates
    # of iteration i see its i earlier steps, without it also step i itself
    assert overlapped_seen == [i for i in range(2, iterations) for _ in range(2)]
    assert serial_seen == [i + 1 for i in range(2, iterations) for _ in range(2)]
    assert reference_seen == overlapped_seen

    # the same networks, targets, normalisers and optimiser states, bit for bit
    assert_same_tensors(overlapped["agent"], reference["agent"], "agent")
    assert overlapped["counters"]["updates"] == reference["counters"]["updates"] == 2 * (iterations - 2)
    # the same transitions (the held-back run never wrote its last one)
    assert overlapped_buffer["steps_written"] == iterations
    assert reference_buffer["steps_written"] == iterations - 1
    for key in module.ReplayBuffer.FIELDS:
        assert torch.equal(overlapped_buffer[key][:, : iterations - 1], reference_buffer[key]), key

    # and the order matters here: the serial run learned from other batches and ended elsewhere
    with pytest.raises(AssertionError):
        assert_same_tensors(serial["agent"]["modules"], overlapped["agent"]["modules"])
