"""Time every piece of a FastTD3 iteration and put each figure next to its hardware floor.

    python scripts/benchmark.py --env T1JoystickFlatTerrain --num-envs 1024 4096 --out bench.json

For each num_envs it times (warm-up first, so every compile is outside the numbers; medians of
repeats): the env step with random actions, bare physics (``mjx.step`` x substeps on the same
model and batch; Playground tasks only), policy inference, replay insert, replay sample, critic
update, actor update and whole iterations (env step + insert + num_updates critic updates + the
actor updates; on CUDA also with a CUDA-graph step mark before every compiled call,
``iteration_marked``), next to the sum of the pieces timed alone, with the task's hyperparameters
from hparams.yaml (override them as with fast_td3.py, after ``--``). Torch-only pieces are timed
with CUDA events; pieces that involve JAX with a host clock around a device synchronisation,
because JAX runs on its own streams.

Floors: arithmetic at the matmul rate measured here in the precision the updates run in (bf16
under --amp, the default on CUDA; float32 otherwise), memory traffic at the device-to-device copy
bandwidth measured here, and the bare physics for the env step. It prints a table and writes JSON.
On CPU, pass tiny sizes, as the test suite's smoke test does:

    python scripts/benchmark.py --env Pendulum-v1 --num-envs 2 --repeats 2 -- --device cpu \
        --batch-size 16 --buffer-size 50 --actor-hidden-dims 8 --critic-hidden-dims 8 --num-atoms 5

With ``--profile`` it then runs torch.profiler over a few critic updates, actor updates and whole
iterations, each apart and called as they are timed, and reports per call the kernels (ops on
CPU) with the most self device time, the kernel count, and device-busy time against the measured
wall time (the rest is launch overhead and idle gaps): printed after the main table and put in
the JSON under "profile".
"""

from __future__ import annotations

import argparse
import contextlib
import json
import statistics
import sys
import time
from pathlib import Path

import torch

import fast_td3
from envs import EnvError, make_env


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)  # waits for every stream on the card, JAX's too


def time_host(fn, device, repeats: int, warmup: int) -> float:
    """Median seconds of ``fn()`` between device synchronisations."""
    for _ in range(warmup):
        fn()
    sync(device)
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        sync(device)
        samples.append(time.perf_counter() - start)
    return statistics.median(samples)


def time_torch(fn, device, repeats: int, warmup: int) -> float:
    """Median seconds of ``fn()`` by CUDA events (host clock on CPU)."""
    if device.type != "cuda":
        return time_host(fn, device, repeats, warmup)
    for _ in range(warmup):
        fn()
    torch.cuda.synchronize(device)
    samples = []
    for _ in range(repeats):
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        fn()
        end.record()
        end.synchronize()
        samples.append(start.elapsed_time(end) / 1000.0)
    return statistics.median(samples)


def measure_ceilings(device: torch.device, dtype: torch.dtype) -> dict[str, float | str]:
    """Matmul FLOP/s in ``dtype`` and copy bandwidth (bytes read + written per second) on this device."""
    n = 8192 if device.type == "cuda" else 512
    a = torch.randn(n, n, device=device, dtype=dtype)
    b = torch.randn(n, n, device=device, dtype=dtype)
    matmul = time_torch(lambda: a @ b, device, repeats=10, warmup=3)
    size = (1 << 28) if device.type == "cuda" else (1 << 22)  # 1 GiB / 16 MiB of float32
    src = torch.randn(size, device=device)
    dst = torch.empty_like(src)
    copy = time_torch(lambda: dst.copy_(src), device, repeats=10, warmup=3)
    return {"matmul_flops": 2 * n**3 / matmul, "matmul_dtype": str(dtype).removeprefix("torch."),
            "copy_bytes_per_s": 2 * src.numel() * 4 / copy}


def mlp_flops(widths: list[int]) -> int:
    """Multiply-adds x 2 of one forward pass of an MLP with these layer widths, per sample."""
    return sum(2 * a * b for a, b in zip(widths[:-1], widths[1:]))


def bare_physics(envs, repeats: int):
    """Seconds of ``substeps`` bare mjx.step calls on the env's batch, or None (not Playground)."""
    if not hasattr(envs, "playground_env"):
        return None, 0
    import jax
    from mujoco import mjx

    task = envs.playground_env
    substeps = int(getattr(task, "n_substeps", round(task.dt / task.sim_dt))) * getattr(envs, "action_repeat", 1)
    model, data = task.mjx_model, envs.env_state.data

    @jax.jit
    def physics(data):
        step = jax.vmap(mjx.step, in_axes=(None, 0))
        return jax.lax.fori_loop(0, substeps, lambda _, d: step(model, d), data)

    def run():
        jax.block_until_ready(physics(data))

    return time_host(run, envs.device, repeats, warmup=2), substeps


def profile_update(step, device, wall: float, steps: int = 5, top: int = 12) -> dict:
    """Profile ``steps`` calls of ``step`` (after warm-up); kernels by self device time, per update."""
    from torch.autograd import DeviceType
    from torch.profiler import ProfilerActivity, profile

    on_cuda = device.type == "cuda"
    for _ in range(3):
        step()
    sync(device)
    with profile(activities=[ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if on_cuda else [])) as prof:
        for _ in range(steps):
            step()
        sync(device)

    def self_us(event) -> float:  # key_averages times are microseconds
        if not on_cuda:
            return float(event.self_cpu_time_total)
        value = getattr(event, "self_device_time_total", None)  # newer torch; older: self_cuda_time_total
        return float(value if value is not None else getattr(event, "self_cuda_time_total", 0.0))

    averages = [event for event in prof.key_averages() if self_us(event) > 0]
    # on CUDA keep the device-side events (kernels, memcpys): CPU ops also carry their kernels' time
    kernels = [event for event in averages if (getattr(event, "device_type", None) != DeviceType.CPU) == on_cuda]
    kernels = sorted(kernels or averages, key=self_us, reverse=True)
    total = sum(map(self_us, kernels))
    busy_ms = total / steps / 1e3
    return {"steps": steps, "wall_ms": wall * 1e3, "busy_ms": busy_ms, "gap_ms": wall * 1e3 - busy_ms,
            "launches": sum(event.count for event in kernels) / steps, "distinct_kernels": len(kernels),
            "kernels": [{"name": str(event.key), "ms": self_us(event) / steps / 1e3,
                         "calls": event.count / steps, "share": self_us(event) / total}
                        for event in kernels[:top]]}


def benchmark(args: fast_td3.Args, repeats: int, profile: bool = False) -> dict:
    device = torch.device("cuda" if args.device == "auto" and torch.cuda.is_available() else
                          ("cpu" if args.device == "auto" else args.device))
    on_cuda = device.type == "cuda"
    envs = make_env(args.env, args.num_envs, args.seed, device, **fast_td3.env_options_of(args))
    agent = fast_td3.FastTD3(args, envs.num_obs, envs.num_critic_obs, envs.num_actions, device)
    agent.autocast["enabled"] = args.amp == "on" or (args.amp == "auto" and on_cuda)
    buffer = fast_td3.ReplayBuffer(args.num_envs, args.buffer_size, envs.num_obs, envs.num_critic_obs,
                                   envs.num_actions, device)
    update_critic, update_actor, policy = agent.update_critic, agent.update_actor, agent.act
    if args.compile == "on" or (args.compile == "auto" and on_cuda):
        mode = args.compile_mode if on_cuda else None
        update_critic = torch.compile(update_critic, mode=mode)
        update_actor = torch.compile(update_actor, mode=mode)
        policy = torch.compile(policy, mode=mode)

    obs, critic_obs = envs.reset()
    random_actions = lambda: torch.rand(args.num_envs, envs.num_actions, device=device) * 2 - 1
    state = {"obs": obs, "critic_obs": critic_obs}

    def env_step():
        state["obs"], _, _, infos = envs.step(random_actions())
        state["critic_obs"] = infos["critic_obs"]

    results = {"env_step": time_host(env_step, device, repeats, warmup=3)}
    results["bare_physics"], substeps = bare_physics(envs, repeats)

    # fill the buffer enough to sample from
    fill = max(args.num_steps, min(args.buffer_size, max(8, args.batch_size // args.num_envs)))
    step_out = {}

    def insert():
        obs_now = state["obs"]
        step_out["result"] = envs.step(random_actions())
        next_obs, rewards, dones, infos = step_out["result"]
        buffer.extend(obs_now, state["critic_obs"], random_actions(), rewards, dones, infos["time_outs"],
                      infos["final_obs"], infos["final_critic_obs"])
        state["obs"], state["critic_obs"] = next_obs, infos["critic_obs"]

    for _ in range(fill):
        insert()
    sample_obs = state["obs"]
    results["policy"] = time_torch(lambda: policy(sample_obs), device, repeats, warmup=3)
    actions = random_actions()
    rewards = torch.zeros(args.num_envs, device=device)
    flags = torch.zeros(args.num_envs, dtype=torch.bool, device=device)
    results["replay_insert"] = time_torch(
        lambda: buffer.extend(sample_obs, state["critic_obs"], actions, rewards, flags, flags, sample_obs,
                              state["critic_obs"]), device, repeats, warmup=3)
    sample = lambda: buffer.sample(args.batch_size, args.num_steps, args.gamma)
    results["replay_sample"] = time_torch(sample, device, repeats, warmup=3)
    batch = sample()

    def critic_step():
        if on_cuda:
            torch.compiler.cudagraph_mark_step_begin()
        return update_critic(batch)

    def actor_step():
        # As in training, where a CUDA-graph step is marked before each critic update and the actor
        # update runs in that step. Back to back without a mark, cudagraph trees may take the calls
        # for one step whose earlier outputs are still live, and time a path (re-recording, output
        # copies, eager fallback) that training never takes.
        if on_cuda:
            torch.compiler.cudagraph_mark_step_begin()
        return update_actor(batch)

    results["critic_update"] = time_torch(critic_step, device, repeats, warmup=5)
    results["actor_update"] = time_torch(actor_step, device, repeats, warmup=5)

    # on average over iterations, as training runs them
    actor_updates_per_iteration = args.num_updates / args.policy_frequency
    state["updates"] = 0

    update_stream = torch.cuda.Stream(device) if on_cuda else None

    def updates(mark_every_call: bool = False):
        for _ in range(args.num_updates):
            batch = buffer.sample(args.batch_size, args.num_steps, args.gamma)
            if on_cuda:
                torch.compiler.cudagraph_mark_step_begin()
            update_critic(batch)
            # counted over all updates, as fast_td3.py counts them (num_updates need not be a
            # multiple of policy_frequency)
            state["updates"] += 1
            if state["updates"] % args.policy_frequency == 0:
                if on_cuda and mark_every_call:
                    torch.compiler.cudagraph_mark_step_begin()
                update_actor(batch)
            agent.soft_update(actor_too=False)

    def iteration(mark_every_call: bool, overlap: bool = False):
        """One training iteration as fast_td3.py runs it, with --overlap (the updates queued on a
        stream of their own before the env step) or without (after the insert)."""
        with torch.no_grad():
            if on_cuda and mark_every_call:
                torch.compiler.cudagraph_mark_step_begin()
            actions = policy(agent.normalize(state["obs"], state["critic_obs"])[0])
        if overlap:
            if update_stream is not None:
                update_stream.wait_stream(torch.cuda.current_stream(device))
            with torch.cuda.stream(update_stream) if update_stream is not None else contextlib.nullcontext():
                updates(mark_every_call)
        next_obs, rewards, dones, infos = envs.step(actions)
        if overlap and update_stream is not None:
            torch.cuda.current_stream(device).wait_stream(update_stream)
        buffer.extend(state["obs"], state["critic_obs"], actions, rewards, dones, infos["time_outs"],
                      infos["final_obs"], infos["final_critic_obs"])
        state["obs"], state["critic_obs"] = next_obs, infos["critic_obs"]
        if not overlap:
            updates(mark_every_call)

    # As training runs it: one CUDA-graph step per critic update, the actor update and the next
    # policy call inside it. Then with a step of their own each, to see whether sharing one costs.
    results["updates"] = time_torch(updates, device, repeats, warmup=3)
    results["iteration"] = time_host(lambda: iteration(False), device, repeats, warmup=3)
    results["iteration_overlap"] = time_host(lambda: iteration(False, overlap=True), device, repeats, warmup=3)
    # (on CPU there is no step to mark: it would time the same iteration again)
    results["iteration_marked"] = time_host(lambda: iteration(True), device, repeats, warmup=3) if on_cuda else None
    # what the iteration would cost if its pieces cost what they cost alone
    pieces_sum = (results["env_step"] + results["policy"] + results["replay_insert"]
                  + args.num_updates * (results["replay_sample"] + results["critic_update"])
                  + actor_updates_per_iteration * results["actor_update"])
    # a whole iteration too: device-busy time against its wall time shows how much of the gap over
    # the pieces' sum is the device waiting for the host
    profiles = None
    if profile:
        profiles = {"critic_update": profile_update(critic_step, device, results["critic_update"]),
                    "actor_update": profile_update(actor_step, device, results["actor_update"]),
                    "iteration": profile_update(lambda: iteration(False), device, results["iteration"]),
                    "iteration_overlap": profile_update(lambda: iteration(False, overlap=True), device,
                                                        results["iteration_overlap"])}

    # --- floors ---
    # the floors at the precision the updates run in: bf16 under autocast, float32 without
    ceilings = measure_ceilings(device, torch.bfloat16 if agent.autocast["enabled"] else torch.float32)
    critic_widths = [envs.num_critic_obs + envs.num_actions, *args.critic_hidden_dims, args.num_atoms]
    actor_widths = [envs.num_obs, *args.actor_hidden_dims, envs.num_actions]
    critic_forward = 2 * mlp_flops(critic_widths)  # twin critics
    actor_forward = mlp_flops(actor_widths)
    # critic update: next actions, target critics, online critics forward and backward (2x forward)
    critic_update_flops = args.batch_size * (actor_forward + critic_forward + 3 * critic_forward)
    # actor update: actor forward+backward, critic forward and backward through its input
    actor_update_flops = args.batch_size * (3 * actor_forward + 3 * critic_forward)
    transition_floats = 2 * (envs.num_obs + envs.num_critic_obs) + envs.num_actions + 3
    sample_bytes = 2 * args.batch_size * transition_floats * 4  # gather: read once, write once
    insert_bytes = 2 * args.num_envs * transition_floats * 4
    flop_s, bytes_s = ceilings["matmul_flops"], ceilings["copy_bytes_per_s"]
    floors = {
        "env_step": results["bare_physics"],
        "policy": args.num_envs * actor_forward / flop_s,
        "replay_insert": insert_bytes / bytes_s,
        "replay_sample": sample_bytes / bytes_s,
        "critic_update": critic_update_flops / flop_s,
        "actor_update": actor_update_flops / flop_s,
    }
    updates_floor = args.num_updates * floors["critic_update"] + actor_updates_per_iteration * floors["actor_update"]
    floors["iteration"] = (results["bare_physics"] or results["env_step"]) + updates_floor
    floors["updates"] = updates_floor
    # overlapped, an iteration can at best cost the longer of the env step and the updates
    floors["iteration_overlap"] = max(results["bare_physics"] or results["env_step"], updates_floor)
    if on_cuda:
        floors["iteration_marked"] = floors["iteration"]
    # The throughput issue's own yardstick: the iteration against the env step as measured (the
    # task's own work on top of physics included) plus the update floors; target <= 1.5.
    env_step_and_update_floors = results["env_step"] + updates_floor
    envs.close()
    return {
        "env": args.env, "num_envs": args.num_envs, "batch_size": args.batch_size, "device": str(device),
        "card": torch.cuda.get_device_name(device) if on_cuda else "cpu", "substeps": substeps,
        "seconds": results, "floor_seconds": floors, "pieces_sum_seconds": pieces_sum, "ceilings": ceilings,
        "env_step_and_update_floors_seconds": env_step_and_update_floors,
        "env_steps_per_s": args.num_envs / results["env_step"],
        "iterations_per_s": 1.0 / results["iteration"],
        "training_env_steps_per_s": args.num_envs / results["iteration"],
        "training_env_steps_per_s_overlap": args.num_envs / results["iteration_overlap"],
        "env_step_and_updates_seconds": {"sum": results["env_step"] + results["updates"],
                                         "max": max(results["env_step"], results["updates"])},
        "profile": profiles,
    }


def number(value: float, decimals: int) -> str:
    """``value`` with ``decimals`` decimals, or in exponent form where that would lose it or overflow
    the column (the tiny CPU sizes give floors of nanoseconds and ratios of thousands)."""
    return f"{value:.{decimals}f}" if 10**-decimals <= abs(value) < 1e4 else f"{value:.2e}"


def table(report: dict) -> str:
    lines = [f"{report['env']}  num_envs={report['num_envs']}  batch={report['batch_size']}  on {report['card']}",
             f"{'piece':<15}{'ms':>10}{'floor ms':>10}{'ratio':>10}"]
    for name, seconds in report["seconds"].items():
        if seconds is None:
            continue
        floor = report["floor_seconds"].get(name)
        ratio = f"{number(seconds / floor, 2):>10}" if floor else f"{'':>10}"
        floor_ms = f"{number(floor * 1e3, 3):>10}" if floor else f"{'':>10}"
        lines.append(f"{name:<15}{seconds * 1e3:10.3f}{floor_ms}{ratio}")
    lines.append(f"sum of the iteration's pieces timed alone {report['pieces_sum_seconds'] * 1e3:.3f} ms")
    yardstick = report["env_step_and_update_floors_seconds"]
    lines.append(f"iteration against env step + update floors ({yardstick * 1e3:.3f} ms): "
                 f"{report['seconds']['iteration'] / yardstick:.2f}x")
    measured = report["env_step_and_updates_seconds"]
    lines.append(f"env step and updates as timed alone: sum {measured['sum'] * 1e3:.3f} ms, "
                 f"max {measured['max'] * 1e3:.3f} ms")
    for name in ("iteration", "iteration_overlap"):
        seconds = report["seconds"][name]
        lines.append(f"{name}: {seconds / measured['sum']:.2f}x their sum, {seconds / measured['max']:.2f}x their max")
    lines.append(f"env-steps/s (env only) {report['env_steps_per_s']:,.0f}; "
                 f"iterations/s {report['iterations_per_s']:.1f} "
                 f"({report['training_env_steps_per_s']:,.0f} env-steps/s while training, "
                 f"{report['training_env_steps_per_s_overlap']:,.0f} with --overlap)")
    ceilings = report["ceilings"]
    lines.append(f"ceilings: {ceilings['matmul_dtype']} matmul {ceilings['matmul_flops'] / 1e12:.3g} TFLOP/s, "
                 f"copy {ceilings['copy_bytes_per_s'] / 1e9:.3g} GB/s")
    return "\n".join(lines)


def profile_table(report: dict) -> str:
    unit, kind = ("device", "kernel") if report["device"].startswith("cuda") else ("CPU (self op time)", "op")
    lines = []
    for update, summary in report["profile"].items():
        lines.append(f"profile {update}: wall {summary['wall_ms']:.3f} ms, busy on {unit} {summary['busy_ms']:.3f} ms, "
                     f"gap {summary['gap_ms']:.3f} ms; {summary['launches']:.0f} {kind} calls, "
                     f"{summary['distinct_kernels']} distinct {kind}s per update")
        lines.append(f"  {kind:<60}{'ms':>9}{'calls':>7}{'share':>7}")
        for kernel in summary["kernels"]:
            name = kernel["name"] if len(kernel["name"]) <= 58 else kernel["name"][:55] + "..."
            lines.append(f"  {name:<60}{kernel['ms']:9.3f}{kernel['calls']:7.0f}{kernel['share']:7.1%}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> list[dict]:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--" in argv:
        argv, overrides = argv[: argv.index("--")], argv[argv.index("--") + 1:]
    else:
        overrides = []
    parser = argparse.ArgumentParser(prog="benchmark.py", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env", required=True)
    parser.add_argument("--num-envs", type=int, nargs="+", default=[1024])
    parser.add_argument("--repeats", type=int, default=20)
    parser.add_argument("--out", type=Path, default=None, help="JSON file for the reports")
    parser.add_argument("--profile", action="store_true", help="profile critic and actor updates and iterations too")
    options = parser.parse_args(argv)
    if options.repeats < 1:
        parser.error(f"--repeats must be at least 1, got {options.repeats}")
    if options.out is not None:  # written only after the timing, which takes minutes
        if not options.out.absolute().parent.is_dir():
            parser.error(f"--out {options.out}: {options.out.absolute().parent} is not a directory; create it or "
                         "pass another --out")
        if options.out.is_dir():
            parser.error(f"--out {options.out} is a directory; pass a file name, for example "
                         f"{options.out / 'bench.json'}")
    # every size's flags are checked before the first is timed (minutes each on a GPU)
    try:
        configs = [fast_td3.parse_args(["--env", options.env, "--num-envs", str(n), *overrides])[0]
                   for n in options.num_envs]
    except (fast_td3.ConfigError, EnvError) as error:
        parser.error(str(error))
    reports = []
    for args in configs:
        try:
            report = benchmark(args, options.repeats, options.profile)
        except (fast_td3.ConfigError, EnvError) as error:  # the replay buffer does not fit, for example
            kept = f"; {options.out} holds the sizes before it" if reports and options.out else ""
            sys.exit(f"benchmark.py: error: --num-envs {args.num_envs}: {error}{kept}")
        print(table(report), flush=True)
        if options.profile:
            print(profile_table(report), flush=True)
        reports.append(report)
        if options.out:  # after every size, so that a later one that fails loses nothing
            options.out.write_text(json.dumps(reports, indent=2))
    return reports


if __name__ == "__main__":
    main()
