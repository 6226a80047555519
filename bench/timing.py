"""What the PyTorch references share: the command line, the thread count, timing and output.

Each reference script (``torch_<bench>.py``) calls :func:`parse` first, then :func:`import_torch`,
times its cases with a :class:`Timer` and ends with :meth:`Timer.report`, which prints one JSON
object on the last line of standard output: ``{"threads": N, "torch": "<version>", "<case>":
median_ms, ...}``. ``cargo xtask bench NAME --torch PYTHON`` reads that line; progress goes to
standard error.
"""

import argparse
import gc
import json
import os
import statistics
import sys
import time

INSTALL = "python3 -m venv ~/torchenv && ~/torchenv/bin/pip install torch==2.15.0 numpy"


def parse(description, cases):
    """Parses ``--threads N``, ``--quick`` and ``--only CASE,...`` and sets the thread count of
    MKL and OpenMP in the environment.

    MKL and OpenMP read ``MKL_NUM_THREADS`` and ``OMP_NUM_THREADS`` when the library loads, so
    this must run before ``import torch``; :func:`import_torch` then also sets PyTorch's own
    intra-op thread count.
    """
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument(
        "--threads", type=int, default=1, help="threads for PyTorch, MKL and OpenMP (default 1)"
    )
    parser.add_argument(
        "--quick", action="store_true", help="a short smoke run: little warm-up, few samples"
    )
    parser.add_argument(
        "--only", default="", help="comma-separated cases to run (default: all of them)"
    )
    args = parser.parse_args()
    if args.threads < 1:
        parser.error(f"--threads must be at least 1, got {args.threads}")
    args.only = [c for c in args.only.split(",") if c]
    unknown = [c for c in args.only if c not in cases]
    if unknown:
        parser.error(f"unknown case(s) {', '.join(unknown)} (known: {', '.join(cases)})")
    if not args.only:
        args.only = list(cases)
    for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(args.threads)
    return args


def import_torch(threads):
    """Imports PyTorch with ``threads`` intra-op threads, or exits with how to install it."""
    try:
        import torch
    except ImportError:
        sys.exit(
            f"error: {sys.executable} has no PyTorch; install it in a virtual environment "
            f"outside the repository: {INSTALL}"
        )
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    return torch


class Timer:
    """Times cases: warm-up calls first, then one wall-clock sample per call; a case's figure is
    the median of its samples in milliseconds.

    The warm-up lasts ``warmup_s`` and at least two calls (the first call of a case allocates its
    buffers and may pick kernels); sampling lasts ``measure_s`` and at least ``min_samples``
    calls. These match the criterion settings of the midl side of each bench. With ``quick``
    every case gets one warm-up call and three samples.
    """

    def __init__(self, threads, quick, warmup_s, measure_s, min_samples):
        self.threads = threads
        self.quick = quick
        self.warmup_s = warmup_s
        self.measure_s = measure_s
        self.min_samples = min_samples
        self.medians = {}

    def time(self, case, call):
        warmup_s, measure_s, min_samples, min_warmup = (
            (0.0, 0.0, 3, 1) if self.quick else (self.warmup_s, self.measure_s, self.min_samples, 2)
        )
        # Python's cycle collector would stop a sample at random; tensors are freed by reference
        # counting without it.
        gc.collect()
        gc.disable()
        try:
            start, calls = time.perf_counter(), 0
            while calls < min_warmup or time.perf_counter() - start < warmup_s:
                call()
                calls += 1
            samples = []
            start = time.perf_counter()
            while len(samples) < min_samples or time.perf_counter() - start < measure_s:
                t0 = time.perf_counter()
                call()
                samples.append(time.perf_counter() - t0)
        finally:
            gc.enable()
        median_ms = statistics.median(samples) * 1e3
        self.medians[case] = median_ms
        print(
            f"{case}: median {median_ms:.3f} ms over {len(samples)} calls "
            f"(min {min(samples) * 1e3:.3f}), {self.threads} thread(s)",
            file=sys.stderr,
        )

    def report(self, torch):
        """Prints the medians as one JSON object on the last line of standard output."""
        out = {"threads": self.threads, "torch": torch.__version__}
        out.update(self.medians)
        print(json.dumps(out), flush=True)
