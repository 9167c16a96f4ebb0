"""Settings shared by the policy-side tests."""

# small and fast: a few hundred steps, tiny batches; phase 1 kept tiny (these tests are about the policy side)
FAST = {
    "n_envs": 2,
    "batch_size": 4,
    "buffer_size": 50,
    "target_update_interval": 10,
    "seed": 0,
    "phase1_kwargs": {"steps": 200, "updates": 5},
}
