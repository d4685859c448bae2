"""How fast the synthetic dataset is written, and how fast the reader scans it.

Generates `--profile` (default: quick, ~23,000 frames) into a temporary folder with
`--workers` processes (default: every core) and prints frames/s; then times
`scan_dataset` with cheap checks (decode=False), with every image decoded (decode=True),
and `content_hash` cold and memoised. Aim (issue 2): at least 1,000 frames/s generated on a
2-core machine.

    python benchmarks/synth_speed.py [--profile quick] [--workers 2] [--image-size 128]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from bench.data.layout import scan_dataset
from bench.data.synth import SYNTH_PROFILES, generate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--profile", default="quick", choices=sorted(SYNTH_PROFILES))
    parser.add_argument("--workers", type=int, default=None)
    parser.add_argument("--image-size", type=int, default=128)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    spec = replace(SYNTH_PROFILES[args.profile], seed=args.seed, image_size=args.image_size)
    workers = args.workers or os.cpu_count()
    print(f"profile {args.profile}, {args.image_size}px, {workers} workers, {os.cpu_count()} cores")
    with tempfile.TemporaryDirectory(prefix="synth-speed-") as tmp:
        # Cache the content-hash memo in the temporary folder too: nothing left behind.
        os.environ["VISFORCE_CACHE"] = str(Path(tmp) / "cache")
        out = Path(tmp) / "data"
        start = time.perf_counter()
        meta = generate(out, spec, progress=False, workers=workers)
        seconds = time.perf_counter() - start
        n = meta["n_frames"]
        print(f"generate: {n:,} frames in {seconds:.2f} s = {n / seconds:,.0f} frames/s")

        for decode in (False, True):
            start = time.perf_counter()
            index = scan_dataset(out, decode=decode)
            seconds = time.perf_counter() - start
            print(
                f"scan_dataset(decode={decode}): {len(index.frames):,} frames in {seconds:.2f} s "
                f"= {len(index.frames) / seconds:,.0f} frames/s ({len(index.problems)} problems)"
            )
        for label in ("cold", "memoised"):
            start = time.perf_counter()
            index.content_hash()
            seconds = time.perf_counter() - start
            print(f"content_hash ({label}): {seconds:.3f} s = {n / seconds:,.0f} frames/s")


if __name__ == "__main__":
    main()
