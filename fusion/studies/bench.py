"""``pivot bench``: speed, measured side by side in one run (these machines are noisy)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from fusion.data.channels import N_CHANNELS
from fusion.data.sequences import TrialSequence
from fusion.data.timing import DT_S
from fusion.dynamics import grip_force
from fusion.learned.config import ModelKind, Preset, preset
from fusion.learned.models import Estimator, build
from fusion.learned.sensor import StreamingSensor
from fusion.learned.threads import one_thread
from fusion.torque import pad_torque

WARMUP_FRAMES = 20


def _percentiles(samples_s: list[float]) -> tuple[float, float]:
    ms = np.array(samples_s) * 1000.0
    return float(np.percentile(ms, 50)), float(np.percentile(ms, 99))


def bench_infer(*, n_frames: int, seed: int) -> list[dict[str, Any]]:
    """Per-frame latency of the streaming RSE-LSTM, small and paper presets, on one thread."""
    with one_thread():
        rng = np.random.default_rng(seed)
        frames = rng.standard_normal((n_frames + WARMUP_FRAMES, N_CHANNELS)).astype(np.float32)
        rows = []
        for which in (Preset.SMALL, Preset.PAPER):
            torch.manual_seed(seed)
            est = StreamingSensor(build(preset(ModelKind.RSE_LSTM, which)))
            samples = []
            for k, frame in enumerate(frames):
                start = time.perf_counter()
                est.step(frame)
                if k >= WARMUP_FRAMES:
                    samples.append(time.perf_counter() - start)
            p50, p99 = _percentiles(samples)
            rows.append({"stage": "network", "preset": which.value, "p50_ms": p50, "p99_ms": p99, "n": len(samples),
                         "tick_budget_share_p99": p99 / (DT_S * 1000.0)})
    small, paper = rows
    paper["p50_vs_small"] = paper["p50_ms"] / small["p50_ms"]
    return rows


def bench_fuse(network: Estimator, params, seqs: list[TrialSequence], *, lag_s: float = 1.0) -> list[dict[str, Any]]:
    """Per-tick latency of network + EKF, and of each stage alone, over real trials; then the
    offline smoother: the batch solve's trials per second (the network's pass not counted; the
    first trial solved once untimed before, as many trials are smoothed in one process, and that
    first call's time, casadi's compilation in it, reported beside), and
    the latency per step with ``lag_s`` of our fixed-lag smoother and of gtsam's iSAM2 one on the
    same factors, with how far each lands from the batch solve — all in one run, on one thread.
    Each fixed-lag smoother first runs the first trial untimed, as an online one would warm up:
    casadi builds its window's map once per window length."""
    from fusion.fused import FusedEstimator
    from fusion.learned.sensor import predict
    from fusion.smoother import FixedLagSmoother, solve_batch
    from fusion.trial_factors import Isam2FixedLag
    from fusion.trial_problem import TrialProblem

    rows = []
    budget_ms = DT_S * 1000.0
    with one_thread():
        net_s, ekf_s, tick_s = [], [], []
        for seq in seqs:
            est = FusedEstimator(network, params, phi0_rad=seq.phi0_rad)
            for frame, cmd in zip(seq.frames, seq.gripper_cmd):
                start = time.perf_counter()
                net = est.network.step(frame)
                mid = time.perf_counter()
                est.ekf.step(net, normal_n=float(grip_force(frame)), gripper_cmd=cmd, torque_nmm=float(pad_torque(frame)))
                end = time.perf_counter()
                net_s.append(mid - start)
                ekf_s.append(end - mid)
                tick_s.append(end - start)
        for stage, samples in (("network", net_s), ("ekf", ekf_s), ("tick", tick_s)):
            p50, p99 = _percentiles(samples)
            rows.append({"stage": stage, "preset": network.config.kind.value, "p50_ms": p50, "p99_ms": p99,
                         "n": len(samples), "tick_budget_share_p99": p99 / budget_ms})
        problems = [TrialProblem(params, predict(network, s).mapped(params.network_map), s) for s in seqs]
        start = time.perf_counter()
        solve_batch(problems[0])  # untimed below: the process's first linearisation compiles casadi's map
        first_call_ms = (time.perf_counter() - start) * 1000.0
        trial_s, iterations, converged, batches = [], [], [], []
        for problem in problems:
            start = time.perf_counter()
            solution = solve_batch(problem)
            trial_s.append(time.perf_counter() - start)
            batches.append(solution.mean)
            iterations.append(solution.iterations)
            converged.append(solution.converged)
        p50, p99 = _percentiles(trial_s)
        rows.append({"stage": "smoother_batch", "per_second": len(seqs) / sum(trial_s), "p50_ms": p50, "p99_ms": p99,
                     "n": len(seqs), "mean_steps": float(np.mean([p.steps for p in problems])),
                     "mean_iterations": float(np.mean(iterations)), "converged_share": float(np.mean(converged)),
                     "first_call_ms": first_call_ms})
        for stage, smoother in (("smoother_fixed_lag_step", FixedLagSmoother), ("isam2_fixed_lag_step", Isam2FixedLag)):
            warm = smoother(problems[0], lag_s)  # untimed: what a first window of each length builds
            for _ in range(problems[0].steps):
                warm.step()
            step_s, gaps = [], []
            for problem, batch in zip(problems, batches):
                lagged, states = smoother(problem, lag_s), []
                for _ in range(problem.steps):
                    start = time.perf_counter()
                    states += lagged.step()
                    step_s.append(time.perf_counter() - start)
                states += lagged.finish()
                means = np.array([mean for _, mean, _ in sorted(states, key=lambda s: s[0])])
                gaps.append(np.degrees(np.abs(means[:, :2] - batch[:, :2])).max(axis=0))
            p50, p99 = _percentiles(step_s)
            rows.append({"stage": stage, "lag_s": lag_s, "p50_ms": p50, "p99_ms": p99, "n": len(step_s),
                         "tick_budget_share_p99": p99 / budget_ms,
                         "max_alpha_gap_to_batch_deg": float(max(g[0] for g in gaps)),
                         "max_omega_gap_to_batch_deg_s": float(max(g[1] for g in gaps))})
    return rows
