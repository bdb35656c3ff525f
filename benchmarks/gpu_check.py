"""GPU measurements of the MuJoCo Warp backend, as JSON lines on stdout (one per measurement).

    python benchmarks/gpu_check.py [--backend warp] [--sizes 1024 4096 8192] [--seconds 5]

1. env: MujicaEnv environment steps per second on the full terrain grid (EnvConfig(ground="grid")),
   at each size, zero actions after a warm-up (every substep: the motor model in torch, then the
   captured physics step; resets, rewards, observations as in training).
2. raw: plain mujoco_warp.step of the same model (the grid height field), world steps per second.
3. iteration: one P3O training iteration of preset("paper") on the grid, 4096 envs x 24 steps,
   collection and update timed separately (the runner's own timers).
4. memory: peak GPU memory, torch's allocator and Warp's memory pool.
Floors (issue 6, H100): >= 200,000 env steps/s at 4096 envs; one iteration <= 1 s.
Each measurement that fails prints {"what": ..., "error": ...} and the script goes on.
Meant to finish within 8 minutes on an H100, the first-run kernel compilation included.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import traceback

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import torch  # noqa: E402

T0 = time.perf_counter()


def emit(what: str, **fields) -> None:
    print(json.dumps({"what": what, **fields, "elapsed_s": round(time.perf_counter() - T0, 1)}), flush=True)


def make_env(backend: str, num_envs: int, device: str):
    from mujica.env import EnvConfig, MujicaEnv

    cfg = EnvConfig(num_envs=num_envs, ground="grid", backend=backend)
    return MujicaEnv(cfg, device=device), cfg


def sync(device: str) -> None:
    if device.startswith("cuda"):
        torch.cuda.synchronize()


def measure_env(backend: str, num_envs: int, device: str, seconds: float) -> None:
    start = time.perf_counter()
    env, _ = make_env(backend, num_envs, device)
    built = time.perf_counter() - start
    actions = torch.zeros(num_envs, env.num_actions, device=device)
    for _ in range(10):  # warm-up: first resets, allocator
        env.step(actions)
    sync(device)
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        env.step(actions)
        steps += 1
    sync(device)
    elapsed = time.perf_counter() - start
    emit("env_steps_per_s", backend=backend, num_envs=num_envs, value=round(steps * num_envs / elapsed),
         policy_steps=steps, build_s=round(built, 1), diverged_total=env.sim.diverged_total,
         floor=200_000 if num_envs == 4096 else None)
    del env


def raw_step_rate(model, nworld: int, seconds: float, device: str, qpos=None) -> dict:
    """Plain mujoco_warp.step of `model` (every world at `qpos`, default qpos0; no control; the
    simulator's contact and constraint pools) in a CUDA graph where the device has one: world steps
    per second, the contact and constraint counts reached, and whether every world stayed finite (a
    blown-up world has no contacts: too cheap)."""
    import mujoco_warp as mjw
    import numpy as np
    import warp as wp

    from mujica.sim.warp import pool_sizes

    dev = wp.get_device(device)
    nconmax, njmax = pool_sizes(model)
    with wp.ScopedDevice(dev):
        m = mjw.put_model(model)
        d = mjw.make_data(model, nworld=nworld, nconmax=nconmax, njmax=njmax)
        if qpos is not None:
            d.qpos.assign(np.tile(np.asarray(qpos, dtype=np.float32), (nworld, 1)))
        mjw.step(m, d)  # compile
        graph = None
        if dev.is_cuda:
            with wp.ScopedCapture() as capture:
                mjw.step(m, d)
            graph = capture.graph
        launch = (lambda: wp.capture_launch(graph)) if graph is not None else (lambda: mjw.step(m, d))
        for _ in range(20):
            launch()
        wp.synchronize_device(dev)
        steps, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            for _ in range(50):
                launch()
            wp.synchronize_device(dev)
            steps += 50
        elapsed = time.perf_counter() - start
        return {"world_steps_per_s": steps * nworld / elapsed, "steps": steps, "graph": graph is not None,
                "nacon": int(d.nacon.numpy()[0]), "max_nefc": int(d.nefc.numpy().max()), "naconmax": int(d.naconmax),
                "njmax": int(d.njmax), "overflow_worlds": int((d.overflow.numpy() != 0).sum()),
                "finite_worlds": int(np.isfinite(d.qpos.numpy()).all(1).sum()),
                "base_z_mean": float(np.nan_to_num(d.qpos.numpy()[:, 2]).mean())}


def measure_raw(num_envs: int, device: str, seconds: float) -> None:
    from mujica.sim.scene import build_model
    from mujica.terrain import TerrainConfig, TerrainGrid

    grid = TerrainGrid(TerrainConfig())
    model = build_model(grid.map)
    # every world starts from a stance settled (on the CPU backend, PD-held) on the first tile's flat
    # centre, then sinks with its motors off: wheels, then legs, on the height field
    from mujica import robot
    from mujica.motor import Motor, MotorConfig
    from mujica.sim import ResetState
    from mujica.sim.cpu import BatchSimulator

    centre = grid.tile_origin(torch.tensor([0]), torch.tensor([0]))[0]
    cpu = BatchSimulator(model, 1, num_threads=1)
    cpu.reset(torch.arange(1), ResetState(
        base_pos=torch.tensor([[float(centre[0]), float(centre[1]), float(grid.height(centre)) + 0.42]]),
        base_quat=torch.tensor([[1.0, 0.0, 0.0, 0.0]]), joint_pos=torch.tensor([robot.DEFAULT_JOINT_POS]),
        joint_vel=torch.zeros(1, 16), base_lin_vel=torch.zeros(1, 3), base_ang_vel=torch.zeros(1, 3)))
    motor = Motor(MotorConfig(kp=80.0, kd=2.0), 1)
    target = motor.targets(torch.zeros(1, 16))
    for _ in range(200):
        cpu.step(motor(target, *cpu.joint_state(), cpu.motor_gain).applied)
    qpos = cpu._qpos[0].numpy().copy()
    out = raw_step_rate(model, num_envs, seconds=seconds, device=device, qpos=qpos)
    # one environment step is 4 physics steps (decimation)
    emit("raw_mujoco_warp_step", num_envs=num_envs, value=round(out["world_steps_per_s"]),
         env_steps_equivalent=round(out["world_steps_per_s"] / 4), **{k: v for k, v in out.items() if k != "world_steps_per_s"})


def measure_iteration(backend: str, device: str, num_envs: int, iterations: int = 3) -> None:
    from mujica.env import MujicaEnv
    from mujica.learn.runner import P3ORunner
    from mujica.presets import preset

    cfg = preset("paper").override(f"env.num_envs={num_envs}").override(f"env.backend={backend!r}")
    cfg = cfg.override(f"device={device!r}")
    env = MujicaEnv(cfg.env, device=device)
    runner = P3ORunner(env, cfg, log_dir=None, device=device)
    for i in range(iterations):  # the first one includes warm-up
        start = time.perf_counter()
        runner.learn(i + 1)
        sync(device)
        total = time.perf_counter() - start
        log = runner.last_log
        emit("train_iteration_s", num_envs=cfg.env.num_envs, steps_per_env=cfg.num_steps_per_env, iteration=i,
             value=round(total, 3), collection_s=round(log["/perf/collection_s"], 3),
             learning_s=round(log["/perf/learning_s"], 3), floor=1.0)


def peak_memory(device: str) -> dict:
    """Peak GPU memory in bytes: torch's allocator, Warp's memory pool high-water mark, and what the
    device holds now."""
    dev = torch.device(device)
    out = {"torch_max_allocated": int(torch.cuda.max_memory_allocated(dev))}
    try:  # the torch numbers stand without Warp
        import warp as wp

        wp_dev = wp.get_device(str(dev))
        if wp.is_mempool_enabled(wp_dev):
            out["warp_mempool_high"] = int(wp.get_mempool_used_mem_high(wp_dev))
    except Exception as err:
        out["warp_error"] = f"{type(err).__name__}: {err}"
    free, total = torch.cuda.mem_get_info(dev)
    out["device_used_now"] = int(total - free)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--backend", default="warp", choices=("cpu", "warp"))
    parser.add_argument("--device", default="cuda:0" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--sizes", type=int, nargs="+", default=[1024, 4096, 8192])
    parser.add_argument("--seconds", type=float, default=5.0, help="timed seconds per measurement")
    parser.add_argument("--skip", nargs="*", default=[], choices=("env", "raw", "iteration"))
    parser.add_argument("--iteration-envs", type=int, default=4096, help="envs of the timed training iteration")
    args = parser.parse_args()
    emit("device", device=args.device, name=torch.cuda.get_device_name() if torch.cuda.is_available() else "cpu",
         torch=torch.__version__)

    def attempt(what: str, fn, *a) -> None:
        try:
            fn(*a)
        except Exception as err:  # report and go on: one failure should not hide the other numbers
            emit(what, error=f"{type(err).__name__}: {err}", trace=traceback.format_exc(limit=4)[-1500:])
        if torch.cuda.is_available():
            torch.cuda.empty_cache()

    if "raw" not in args.skip:
        for n in args.sizes:
            attempt("raw_mujoco_warp_step", measure_raw, n, args.device, args.seconds)
    if "env" not in args.skip:
        for n in args.sizes:
            attempt("env_steps_per_s", measure_env, args.backend, n, args.device, args.seconds)
    if "iteration" not in args.skip:
        attempt("train_iteration_s", measure_iteration, args.backend, args.device, args.iteration_envs)
    emit("peak_memory_bytes", **(peak_memory(args.device) if args.device.startswith("cuda") else {}))


if __name__ == "__main__":
    main()
