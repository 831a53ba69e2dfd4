"""Shared test setup: JAX's persistent compilation cache, so that a Playground env built twice with
the same shapes (a training and an evaluation env, or two tests) compiles once per session."""

import pytest


@pytest.fixture(scope="session", autouse=True)
def jax_compilation_cache(tmp_path_factory):
    import jax

    jax.config.update("jax_compilation_cache_dir", str(tmp_path_factory.mktemp("jax_cache")))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)


@pytest.fixture(scope="session", autouse=True)
def one_torch_thread():
    # The test networks are tiny; torch's intra-op threads would only fight the SubprocVecEnv
    # workers for the two CPU cores (about 10x slower here). Results are the same.
    import torch

    torch.set_num_threads(1)
