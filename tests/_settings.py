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


def set_at(index, value):
    """A function that returns a copy of an array with ``array[index] = value`` (a malformed saved state)."""

    def change(array):
        array = array.copy()
        array[index] = value
        return array

    return change
