"""``pivot bench``: speed, measured side by side in one run (these machines are noisy)."""

from __future__ import annotations

import time
from typing import Any

import numpy as np
import torch

from fusion.channels import N_CHANNELS
from fusion.learned.config import ModelKind, Preset, preset
from fusion.learned.models import build
from fusion.learned.streaming import StreamingEstimator
from fusion.timing import DT_S

WARMUP_FRAMES = 20


def _percentiles(samples_s: list[float]) -> tuple[float, float]:
    ms = np.array(samples_s) * 1000.0
    return float(np.percentile(ms, 50)), float(np.percentile(ms, 99))


def bench_infer(*, n_frames: int, seed: int) -> list[dict[str, Any]]:
    """Per-frame latency of the streaming RSE-LSTM, small and paper presets, on one thread."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        rng = np.random.default_rng(seed)
        frames = rng.standard_normal((n_frames + WARMUP_FRAMES, N_CHANNELS)).astype(np.float32)
        rows = []
        for which in (Preset.SMALL, Preset.PAPER):
            torch.manual_seed(seed)
            est = StreamingEstimator(build(preset(ModelKind.RSE_LSTM, which)))
            samples = []
            for k, frame in enumerate(frames):
                start = time.perf_counter()
                est.step(frame)
                if k >= WARMUP_FRAMES:
                    samples.append(time.perf_counter() - start)
            p50, p99 = _percentiles(samples)
            rows.append({"stage": "network", "preset": which.value, "p50_ms": p50, "p99_ms": p99, "n": len(samples),
                         "tick_budget_share_p99": p99 / (DT_S * 1000.0)})
    finally:
        torch.set_num_threads(threads)
    small, paper = rows
    paper["p50_vs_small"] = paper["p50_ms"] / small["p50_ms"]
    return rows
