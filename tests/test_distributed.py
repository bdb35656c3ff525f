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
    unused = torch.nn.Parameter(torch.ones(3))  # no gradient on any rank: stays without one
    x = torch.randn(11, 5, generator=torch.Generator().manual_seed(100 + world.rank))
    net(x).pow(2).mean().backward()
    own = [p.grad.clone() for p in net.parameters()]
    distributed.average_gradients([*net.parameters(), unused], world)
    return own, [p.grad.clone() for p in net.parameters()], unused.grad


def _collectives(world: World):
    m = distributed.mean(torch.tensor([1.0 + world.rank]), world)
    t = distributed.total(torch.tensor([2 + world.rank]), world)
    objects = distributed.gather_objects({"rank": world.rank}, world)
    w = torch.full((4,), float(world.rank))
    distributed.broadcast_tensors([w], world)
    distributed.check_identical([w], world, "the weights")
    return m, t, objects, w


def _primitives(world: World):
    """The gradient mean, the other collectives, and a refused difference, in one pair of processes."""
    out = {"gradients": _gradients(world), "collectives": _collectives(world)}
    try:
        distributed.check_identical([torch.tensor([float(world.rank)])], world, "the actor's weights")
        out["differ"] = "accepted"
    except JobError as error:
        out["differ"] = str(error)
    return out


def _peer_dies(world: World):
    if world.rank == 1:
        os._exit(3)  # gone without a word
    p = torch.nn.Parameter(torch.ones(2))
    p.grad = torch.ones(2)
    distributed.average_gradients([p], world)


# --- tests -------------------------------------------------------------------------------------------
def test_one_process_world_is_the_identity():
    world = distributed.world_from_environment({})
    assert world == World() and not world.distributed and world.leader
    p = torch.nn.Parameter(torch.ones(2))
    p.grad = torch.tensor([1.0, 2.0])
    distributed.average_gradients([p], world)
    assert p.grad.tolist() == [1.0, 2.0]
    x = torch.ones(2, 3)
    assert distributed.mean(x, world) is x and distributed.gather_objects(5, world) == [5]


def test_torchrun_environment_is_checked():
    assert distributed.world_from_environment({"RANK": "1", "LOCAL_RANK": "1", "WORLD_SIZE": "2"}) == World(1, 1, 2)
    with pytest.raises(JobError, match="inconsistent"):
        distributed.world_from_environment({"RANK": "2", "LOCAL_RANK": "0", "WORLD_SIZE": "2"})
    with pytest.raises(JobError, match="not numbers"):
        distributed.world_from_environment({"RANK": "x", "WORLD_SIZE": "2"})
    assert distributed.rank_device(World(1, 1, 2), "cuda") == "cuda:1"
    assert distributed.rank_device(World(1, 1, 2), "cpu") == "cpu"


@pytest.fixture(scope="module")
def primitives():
    results = run_ranks(_primitives)
    assert all(status == "ok" for status, _ in results.values()), results
    return results[0][1], results[1][1]


def test_gradients_are_the_mean_over_ranks_bit_identically(primitives):
    (own0, avg0, unused0), (own1, avg1, unused1) = (r["gradients"] for r in primitives)
    for a, b, g0, g1 in zip(avg0, avg1, own0, own1):
        assert torch.equal(a, b)  # identical bits on both ranks
        assert torch.equal(a, (g0 + g1) / 2)  # the mean of the two gradient sets, exactly
        assert not torch.equal(g0, g1)  # the ranks had different data
    assert unused0 is None and unused1 is None


def test_mean_total_gather_and_broadcast(primitives):
    for result in primitives:
        m, t, objects, w = result["collectives"]
        assert m.item() == 1.5 and t.item() == 5
        assert objects == [{"rank": 0}, {"rank": 1}]
        assert torch.equal(w, torch.zeros(4))  # rank 0's values


def test_ranks_that_differ_are_refused(primitives):
    for result in primitives:
        assert "the actor's weights differ between ranks" in result["differ"]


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


# --- data-parallel training ------------------------------------------------------------------------
import copy  # noqa: E402
import functools  # noqa: E402
import threading  # noqa: E402

from conftest import TINY_RUN  # noqa: E402


def tiny(name: str, root: str, **fields):
    from mujica.presets import preset

    cfg = preset(name)
    for item in (*TINY_RUN, "env.num_envs=8", "iterations=3", f"log_root={root!r}",
                 *(f"{k}={v!r}" for k, v in fields.items())):
        cfg = cfg.override(item)
    return cfg


def p3o_tensors(runner) -> list[torch.Tensor]:
    return [*distributed.module_tensors(runner.alg.model), *distributed.module_tensors(runner.estimator.estimator)]


def _p3o_run(world: World, root: str) -> dict:
    """3 iterations of the cpu preset (fingerprints of every network after each update), then a resume
    of its second checkpoint redoing the third."""
    from mujica.train import prepare

    runner, log_dir, _ = prepare(tiny("cpu", root), world=world)
    prints = []
    for k in (1, 2, 3):
        runner.learn(k)
        prints.append(distributed.fingerprint(p3o_tensors(runner)))
    folders = sorted(os.listdir(root))
    resumed, resumed_dir, _ = prepare(resume=os.path.join(log_dir, "model_2.pt"), world=world)
    resumed.learn(3)
    return {"prints": prints, "resumed": distributed.fingerprint(p3o_tensors(resumed)), "folders": folders,
            "files": sorted(os.listdir(log_dir)), "resumed_dir": resumed_dir, "log": runner.last_log}


class ThreadCollectives:
    """The five collectives between threads of one process, as plain tensor arithmetic: the reference
    a data-parallel run must equal (a gradient's all-reduce is the sum of the ranks' gradients)."""

    def __init__(self, rank: int, shared: dict):
        self.rank, self.shared = rank, shared

    def _exchange(self, value) -> list:
        slots, barrier = self.shared["slots"], self.shared["barrier"]
        slots[self.rank] = value
        barrier.wait()
        out = list(slots)
        barrier.wait()
        return out

    def all_reduce_sum(self, tensor):
        tensor.copy_(functools.reduce(torch.add, self._exchange(tensor.clone())))

    def all_gather(self, tensor):
        return [t.clone() for t in self._exchange(tensor.clone())]

    def all_gather_object(self, obj):
        return copy.deepcopy(self._exchange(obj))

    def broadcast(self, tensor):
        tensor.copy_(self._exchange(tensor.clone())[0])

    def barrier(self):
        self.shared["barrier"].wait()


def run_in_threads(fn, size: int = 2) -> list:
    """fn(world) for each rank in a thread of this process, joined by ThreadCollectives."""
    import mujica.train

    shared = {"slots": [None] * size, "barrier": threading.Barrier(size)}
    build_lock = threading.Lock()
    make_runner = mujica.train._make_runner
    out: list = [None] * size

    def locked(*args, **kwargs):  # the global RNG seeds the networks: one rank builds at a time
        with build_lock:
            return make_runner(*args, **kwargs)

    def target(rank):
        try:
            out[rank] = fn(World(rank, rank, size, collectives=ThreadCollectives(rank, shared)))
        except BaseException as error:  # noqa: BLE001 - reported below
            out[rank] = error
            shared["barrier"].abort()

    # rsl_rl's normalizer reduces through torch.distributed itself: here, through this thread's rank
    local = threading.local()
    patched = {"is_initialized": lambda: True,
               "all_reduce": lambda tensor, op=None, **_: local.collectives.all_reduce_sum(tensor)}
    saved = {name: getattr(torch.distributed, name) for name in patched}

    def target_with_rank(rank):
        local.collectives = ThreadCollectives(rank, shared)
        target(rank)

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    mujica.train._make_runner = locked
    for name, replacement in patched.items():
        setattr(torch.distributed, name, replacement)
    try:
        workers = [threading.Thread(target=target_with_rank, args=(r,)) for r in range(size)]
        for w in workers:
            w.start()
        for w in workers:
            w.join()
    finally:
        mujica.train._make_runner = make_runner
        for name, original in saved.items():
            setattr(torch.distributed, name, original)
        torch.set_num_threads(threads)
    for result in out:
        if isinstance(result, BaseException):
            raise result
    return out


def test_two_ranks_train_identical_networks_equal_to_averaged_gradients_and_resume_exactly(tmp_path):
    results = run_ranks(functools.partial(_p3o_run, root=str(tmp_path / "gloo")), timeout=600)
    assert all(status == "ok" for status, _ in results.values()), results
    zero, one = results[0][1], results[1][1]
    assert zero["prints"] == one["prints"]  # bit-identical after every update
    assert len(set(zero["prints"])) == 3  # and the updates changed them
    assert zero["folders"] == one["folders"] and len(zero["folders"]) == 1  # one run folder
    assert [f for f in zero["files"] if f.startswith("model_")] == ["model_1.pt", "model_2.pt", "model_3.pt"]
    assert zero["resumed"] == one["resumed"] == zero["prints"][2]  # the resume redoes iteration 3 exactly
    # the same two ranks as threads of one process whose collectives are plain sums of the two ranks' values
    reference = run_in_threads(functools.partial(_p3o_run, root=str(tmp_path / "threads")))
    assert reference[0]["prints"] == zero["prints"]
    timing = lambda log: {k: v for k, v in log.items() if not k.startswith("/perf/")}  # noqa: E731
    assert timing(reference[0]["log"]) == timing(zero["log"])  # every scalar the run logs


def test_a_distributed_checkpoint_resumes_only_with_as_many_ranks(tmp_path):
    from mujica.learn import checkpoint
    from mujica.train import prepare

    runner, log_dir, _ = prepare(tiny("cpu", str(tmp_path), iterations=1))
    runner.learn(1)
    state, header = checkpoint.load_checkpoint(runner.last_checkpoint)
    header["world_size"] = 2  # as a 2-rank run writes it
    checkpoint.save_checkpoint(runner.last_checkpoint, {k: v for k, v in state.items() if k != checkpoint.HEADER},
                               algo=header["algo"], config=header["config"], iteration=header["iteration"],
                               budget=header["budget"], world_size=2)
    with pytest.raises(checkpoint.CheckpointError, match=r"saved by a run of 2 rank\(s\); resume it with as many "
                                                         r"\(torchrun --nproc_per_node=2\), not 1"):
        prepare(resume=log_dir)


def _lose_rank_one(world: World, root: str) -> dict:
    from mujica.train import train

    cfg = tiny("cpu", root)
    if world.rank == 1:  # rank 1 dies in its second update, after the first checkpoint
        import mujica.learn.p3o as p3o

        update = p3o.P3O.update
        calls = []

        def dying(self):
            calls.append(1)
            if len(calls) == 2:
                os._exit(7)
            return update(self)

        p3o.P3O.update = dying
    train(cfg, world=world)
    return {}


def test_a_lost_rank_stops_the_run_with_one_line_and_the_last_checkpoint_loads(tmp_path):
    from mujica.learn import checkpoint

    ctx = mp.get_context("spawn")
    out = ctx.Queue()
    port = free_port()
    fn = functools.partial(_lose_rank_one, root=str(tmp_path))
    procs = [ctx.Process(target=_rank_main, args=(r, 2, port, fn, out)) for r in range(2)]
    for p in procs:
        p.start()
    rank, status, message = out.get(timeout=300)
    for p in procs:
        p.join(timeout=60)
    assert procs[1].exitcode == 7 and rank == 0 and status == "error"
    first = message.splitlines()[0]
    assert first.startswith("RankLost: rank 0 of 2: another rank stopped or cannot be reached during ")
    assert "the last checkpoint is " in first and first.rstrip().endswith("model_1.pt")
    (run,) = os.listdir(tmp_path)
    state, header = checkpoint.load_checkpoint(os.path.join(tmp_path, run, "model_1.pt"))
    assert header["world_size"] == 2 and len(state["ranks"]) == 2 and header["iteration"] == 1


def _baseline_and_selector(world: World, root: str, policy: str) -> dict:
    from mujica.learn.selector import SelectorConfig
    from mujica.train import prepare

    ppo, _, _ = prepare(tiny("ppo", os.path.join(root, "ppo"), iterations=2), world=world)
    ppo.learn_until(2)
    cfg = SelectorConfig(policy=policy)
    for item in (*TINY_RUN, "env.num_envs=8", f"log_root={os.path.join(root, 'selector')!r}"):
        cfg = cfg.override(item)
    selector, _, _ = prepare(cfg, world=world)
    selector.learn_until(2)
    return {"ppo": distributed.fingerprint([*distributed.module_tensors(ppo.alg.actor),
                                             *distributed.module_tensors(ppo.alg.critic)]),
            "selector": distributed.fingerprint([*distributed.module_tensors(selector.alg.actor),
                                                  *distributed.module_tensors(selector.alg.critic)]),
            "selector_steps": selector.budget()["env_steps"],
            "steps_per_rank_iteration": cfg.num_steps_per_env * cfg.decision_steps * cfg.env.num_envs}


def test_rsl_rl_ppo_and_the_selector_train_identical_networks_on_two_ranks(tmp_path, tiny_runs):
    policy = os.path.join(tiny_runs["p3o"].log_dir, "policy.pt")
    results = run_ranks(functools.partial(_baseline_and_selector, root=str(tmp_path), policy=policy), timeout=600)
    assert all(status == "ok" for status, _ in results.values()), results
    zero, one = results[0][1], results[1][1]
    assert zero["ppo"] == one["ppo"] and zero["selector"] == one["selector"]
    assert zero["selector_steps"] == 2 * 2 * zero["steps_per_rank_iteration"]  # 2 iterations x 2 ranks
