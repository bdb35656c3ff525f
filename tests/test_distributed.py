"""torch.distributed primitives on two CPU ranks (gloo): what data-parallel training is built from."""

from __future__ import annotations

import os
import socket
import traceback

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp

from mujica.config import JobError
from mujica.learn import distributed
from mujica.learn.distributed import World


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _convert(obj, kind):
    """Tensors <-> numpy arrays, through lists, tuples and dicts: tensors sent through a multiprocessing
    queue live in shared memory that dies with the rank's process."""
    if isinstance(obj, (list, tuple)):
        return type(obj)(_convert(o, kind) for o in obj)
    if isinstance(obj, dict):
        return {k: _convert(v, kind) for k, v in obj.items()}
    if kind == "numpy" and isinstance(obj, torch.Tensor):
        return obj.detach().numpy().copy()
    if kind == "torch" and isinstance(obj, np.ndarray):
        return torch.from_numpy(obj)
    return obj


def _rank_main(rank: int, size: int, port: int, fn, out) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), RANK=str(rank), LOCAL_RANK=str(rank),
                      WORLD_SIZE=str(size))
    torch.set_num_threads(1)
    world = distributed.world_from_environment()
    try:
        distributed.init(world, "cpu", timeout_s=30)
        out.put((rank, "ok", _convert(fn(world), "numpy")))
    except BaseException as error:  # reported to the test, which fails with it
        out.put((rank, "error", f"{type(error).__name__}: {error}\n{traceback.format_exc()}"))
    finally:
        distributed.close(world)


def run_ranks(fn, size: int = 2, timeout: float = 60.0) -> dict[int, tuple[str, object]]:
    """fn(world) on `size` CPU processes; {rank: (status, result)}."""
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    port = free_port()
    procs = [ctx.Process(target=_rank_main, args=(r, size, port, fn, out)) for r in range(size)]
    for p in procs:
        p.start()
    results = {}
    for _ in range(size):
        rank, status, value = out.get(timeout=timeout)
        results[rank] = (status, _convert(value, "torch"))
    for p in procs:
        p.join(timeout=timeout)
    return results


# --- rank functions (module level: spawn pickles them by name) --------------------------------------
def _gradients(world: World):
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(5, 7), torch.nn.Tanh(), torch.nn.Linear(7, 2))
    unused = torch.nn.Parameter(torch.ones(3))  # no gradient on any rank: reduced as zeros
    x = torch.randn(11, 5, generator=torch.Generator().manual_seed(100 + world.rank))
    net(x).pow(2).mean().backward()
    own = [p.grad.clone() for p in net.parameters()]
    distributed.average_gradients([*net.parameters(), unused], world)
    return own, [p.grad.clone() for p in net.parameters()], unused.grad.clone()


def _collectives(world: World):
    x = torch.arange(6.0).reshape(3, 2) + 10 * world.rank
    gathered = distributed.gather_rows(x, world)
    m = distributed.mean(torch.tensor([1.0 + world.rank]), world)
    t = distributed.total(torch.tensor([2 + world.rank]), world)
    objects = distributed.gather_objects({"rank": world.rank}, world)
    w = torch.full((4,), float(world.rank))
    distributed.broadcast_tensors([w], world)
    distributed.check_identical([w], world, "the weights")
    return gathered, m, t, objects, w


def _differ(world: World):
    distributed.check_identical([torch.tensor([float(world.rank)])], world, "the actor's weights")


def _peer_dies(world: World):
    if world.rank == 1:
        os._exit(3)  # gone without a word
    distributed.average_gradients([torch.nn.Parameter(torch.ones(2))], world)


# --- tests -------------------------------------------------------------------------------------------
def test_one_process_world_is_the_identity():
    world = distributed.world_from_environment({})
    assert world == World() and not world.distributed and world.leader
    p = torch.nn.Parameter(torch.ones(2))
    p.grad = torch.tensor([1.0, 2.0])
    distributed.average_gradients([p], world)
    assert p.grad.tolist() == [1.0, 2.0]
    x = torch.ones(2, 3)
    assert distributed.gather_rows(x, world) is x and distributed.gather_objects(5, world) == [5]


def test_torchrun_environment_is_checked():
    assert distributed.world_from_environment({"RANK": "1", "LOCAL_RANK": "1", "WORLD_SIZE": "2"}) == World(1, 1, 2)
    with pytest.raises(JobError, match="inconsistent"):
        distributed.world_from_environment({"RANK": "2", "LOCAL_RANK": "0", "WORLD_SIZE": "2"})
    with pytest.raises(JobError, match="not numbers"):
        distributed.world_from_environment({"RANK": "x", "WORLD_SIZE": "2"})
    assert distributed.rank_device(World(1, 1, 2), "cuda") == "cuda:1"
    assert distributed.rank_device(World(1, 1, 2), "cpu") == "cpu"


def test_gradients_are_the_mean_over_ranks_bit_identically():
    results = run_ranks(_gradients)
    assert all(status == "ok" for status, _ in results.values()), results
    (own0, avg0, unused0), (own1, avg1, unused1) = results[0][1], results[1][1]
    for a, b, g0, g1 in zip(avg0, avg1, own0, own1):
        assert torch.equal(a, b)  # identical bits on both ranks
        assert torch.equal(a, (g0 + g1) / 2)  # the mean of the two gradient sets, exactly
        assert not torch.equal(g0, g1)  # the ranks had different data
    assert torch.equal(unused0, torch.zeros(3)) and torch.equal(unused1, torch.zeros(3))


def test_gather_mean_total_broadcast():
    results = run_ranks(_collectives)
    assert all(status == "ok" for status, _ in results.values()), results
    for rank in (0, 1):
        gathered, m, t, objects, w = results[rank][1]
        assert torch.equal(gathered, torch.cat([torch.arange(6.0).reshape(3, 2), torch.arange(6.0).reshape(3, 2) + 10]))
        assert m.item() == 1.5 and t.item() == 5
        assert objects == [{"rank": 0}, {"rank": 1}]
        assert torch.equal(w, torch.zeros(4))  # rank 0's values


def test_ranks_that_differ_are_refused():
    results = run_ranks(_differ)
    for status, message in results.values():
        assert status == "error" and "the actor's weights differ between ranks" in message


def test_a_lost_rank_stops_the_other_with_one_clear_line():
    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    port = free_port()
    procs = [ctx.Process(target=_rank_main, args=(r, 2, port, _peer_dies, out)) for r in range(2)]
    for p in procs:
        p.start()
    rank, status, message = out.get(timeout=90)
    for p in procs:
        p.join(timeout=30)
    assert rank == 0 and status == "error"
    assert message.startswith("RankLost: rank 0 of 2: another rank stopped or cannot be reached during the "
                              "gradient all-reduce")
    assert procs[1].exitcode == 3
