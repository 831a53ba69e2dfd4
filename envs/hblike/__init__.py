"""HumanoidBench-like H1 tasks on CPU MuJoCo (placeholder: the suite lands with its own issue)."""
