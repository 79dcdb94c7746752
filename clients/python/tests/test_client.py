import pickle

import grpc
import numpy as np
import pytest

from stance.batch import Batch, make_config
from stance.client import Client, StanceError, from_numpy, to_numpy


def test_auto_spawn_and_clean_shutdown():
    client = Client()
    process = client._owned.process
    assert "hopper" in client.robots()
    client.close()
    assert process.poll() is not None, "the server stopped with its client"


def test_tensors_decode_without_copy():
    t = from_numpy(np.arange(6, dtype=np.float32).reshape(2, 3), "<f4")
    a = to_numpy(t)
    assert a.shape == (2, 3) and not a.flags.writeable
    assert a[1, 2] == 5.0


def test_errors_carry_the_status_and_the_field(client):
    batch = Batch("hopper", 2, client=client)
    batch.reset()
    with pytest.raises(StanceError) as wrong:
        batch.step(np.zeros((2, 3), dtype=np.float32))
    assert wrong.value.code == grpc.StatusCode.INVALID_ARGUMENT
    assert "actions" in wrong.value.message
    with pytest.raises(StanceError) as bad:
        Batch("hopper", 1, make_config(energy_weight=-1.0), client=client).reset()
    assert "config.task.energy_weight" in bad.value.message
    with pytest.raises(TypeError):
        make_config(not_a_knob=1.0)


def test_batches_pickle_and_reconnect(client):
    batch = Batch("hopper", 2, seed=3, client=client)
    first = batch.reset(seeds=[5, 6]).copy()
    clone = pickle.loads(pickle.dumps(batch))
    assert np.array_equal(clone.reset(seeds=[5, 6]), first), "a fresh server batch, same seeds"


def test_snapshot_restore(client):
    batch = Batch("hopper", 1, client=client)
    batch.reset(seeds=[1])
    state = batch.snapshot(0)
    actions = np.full((1, 2), 0.3, dtype=np.float32)
    ahead = batch.step(actions).observations.copy()
    batch.restore(0, state)
    assert np.array_equal(batch.step(actions).observations, ahead)
