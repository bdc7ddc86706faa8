"""Timing of the simulator: ``python -m service.synthetic.benchmark [--reps 5]``.

Prints the best-of-N wall time of one full-size (1920 x 1200) ``render_scan`` and of ``write_scan``,
and the process CPU time (the one-core figure on a shared machine). Pin to one core for a strict
one-core wall time: ``OMP_NUM_THREADS=1 taskset -c 0 python -m service.synthetic.benchmark``.
"""

from __future__ import annotations

import argparse
import tempfile
import time


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--week", type=int, default=5)
    ap.add_argument("--view", default="oblique")
    args = ap.parse_args(argv)

    from service.synthetic import SimConfig, render_scan, write_scan
    from service.synthetic.season import make_plants

    cfg = SimConfig(view=args.view)
    plant = make_plants(1, args.week + 1, seed=7, config=cfg)[0]
    t0 = time.perf_counter()
    state = plant.state(args.week)
    t_state = time.perf_counter() - t0
    times, cpu = [], []
    scan = None
    for i in range(args.reps):
        t0, c0 = time.perf_counter(), time.process_time()
        scan = render_scan(state, cfg, seed=i)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    assert scan is not None
    with tempfile.TemporaryDirectory() as d:
        t0 = time.perf_counter()
        write_scan(scan, d)
        t_write = time.perf_counter() - t0
    n_leaves = len(scan.truth["leaves"])
    print(f"plant state (week {args.week}, {len(state.leaves)} leaflets): {t_state * 1000:.1f} ms")
    print(
        f"render_scan 1920x1200 {args.view}: best {min(times):.3f} s, median {sorted(times)[len(times) // 2]:.3f} s over {args.reps} ({n_leaves} visible leaves); CPU best {min(cpu):.3f} s"
    )
    print(f"write_scan (all 8 files): {t_write:.3f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
