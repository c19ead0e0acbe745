"""A/B timing of the hallucination kernels, the classical matcher and the lite network: a baseline commit against
this working tree, the two versions called alternately on the same inputs in one process (on a machine shared
with other jobs, separate runs are not comparable; alternating calls see the same load), base first in even
rounds and new first in odd ones. The whole comparison runs twice, in two processes: one loads the baseline's
kernels first, the other the working tree's. On this machine a kernel loaded first into a process ran 15-20 %
faster than an identical copy loaded after it (docs/performance.md), so one process alone favours one side; the
two orders cancel that, and the table shows both.

The baseline's ``worksharing``, ``_intrinsics``, ``hallucination.bth`` / ``vsh``, ``backbones._sgm``,
``backbones.classical`` and ``backbones.nn.lite_net`` are extracted with ``git archive`` into a temporary folder
and imported under other names (their imports of each other rewritten); everything else comes from this tree.
Prints, per row, the median and 25th percentile of the wall time and the median process CPU time (all threads)
in ms, each the mean of the two processes' values, and each process's wall median.

    python benchmarks/kernels_ab.py --base main --rounds 40 --rows bth,vsh,pct,classical,lite

The lite row runs both versions of the network with the shipped MDES baseline weights under inference mode.
"""
from __future__ import annotations

import argparse
import io
import json
import os
import re
import subprocess
import sys
import tarfile
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# baseline module → (name it is imported as, rewrites of its imports)
MODULES = {
    "levstereo_core/_intrinsics.py": "ab_intrinsics",
    "levstereo_core/worksharing.py": "ab_worksharing",
    "levstereo_core/fusion/bth.py": "ab_bth",
    "levstereo_core/fusion/vsh.py": "ab_vsh",
    "levstereo_core/backbones/_sgm.py": "ab_sgm",
    "levstereo_core/backbones/classical.py": "ab_classical",
    "levstereo_core/backbones/nn/lite_net.py": "ab_lite_net",
}
REWRITES = [
    (r"^from levstereo_core import worksharing$", "import ab_worksharing as worksharing"),
    (r"^from levstereo_core\.worksharing import ", "from ab_worksharing import "),
    (r"^from levstereo_core\._intrinsics import ", "from ab_intrinsics import "),
    (r"^from levstereo_core\.backbones import _sgm$", "import ab_sgm as _sgm"),
]


def extract_baseline(ref: str, folder: str) -> None:
    archive = subprocess.run(["git", "-C", ROOT, "archive", ref, *MODULES], check=True, capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
        for path, name in MODULES.items():
            member = tar.extractfile(path)
            if member is None:
                continue
            text = member.read().decode()
            for pattern, repl in REWRITES:
                text = re.sub(pattern, repl, text, flags=re.M)
            with open(os.path.join(folder, name + ".py"), "w") as f:
                f.write(text)


def rows(which: list[str]):
    import ab_bth
    import ab_classical
    import ab_vsh
    from levstereo_core.backbones import classical as new_classical
    from benchmarks.backbones import render_stacks, synthetic_pair
    from benchmarks.hallucination import HEIGHT, WIDTH, _hints, _stream
    from levstereo_core.fusion import bth as new_bth_mod  # noqa: F401 (the package)
    from levstereo_core.fusion import bth, vsh, value_range, BTHConfig, VSHConfig

    rng = np.random.default_rng(2024)
    gen = np.random.default_rng(0)
    fns = {}
    if "bth" in which:
        left, right = _stream(rng, 500_000, 50_000_000), _stream(rng, 500_000, 50_000_000)
        hints = _hints(rng, 3000)
        for share in (True, False):
            tag = "" if share else " (calling thread only)"
            fns[f"BTH repeated{tag}, base"] = lambda s=share: ab_bth.bth(
                left, right, hints, t_z=50_000_000, config=ab_bth.BTHConfig(parallel_merge=s), rng=gen)
            fns[f"BTH repeated{tag}, new"] = lambda s=share: bth(
                left, right, hints, t_z=50_000_000, config=BTHConfig(parallel_merge=s), rng=gen)
    hints = _hints(rng, 3000)
    stack_l = rng.random((12, HEIGHT, WIDTH), dtype=np.float32)
    stack_r = rng.random((12, HEIGHT, WIDTH), dtype=np.float32)
    if "vsh" in which:
        work_l, work_r = stack_l.copy(), stack_r.copy()
        fns["VSH in place, base"] = lambda: ab_vsh.vsh(work_l, work_r, hints, config=ab_vsh.VSHConfig(), rng=gen,
                                                       inplace=True)
        fns["VSH in place, new"] = lambda: vsh(work_l, work_r, hints, config=VSHConfig(), rng=gen, inplace=True)
        fns["VSH two copies, base"] = lambda: ab_vsh.vsh(stack_l, stack_r, hints, config=ab_vsh.VSHConfig(), rng=gen)
        fns["VSH two copies, new"] = lambda: vsh(stack_l, stack_r, hints, config=VSHConfig(), rng=gen)
    if "pct" in which:
        sparse_l = np.where(stack_l < 0.3, stack_l, 0).astype(np.float32)
        sparse_r = np.where(stack_r < 0.3, stack_r, 0).astype(np.float32)
        fns["VSH percentile range, base"] = lambda: ab_vsh.value_range(
            sparse_l, sparse_r, ab_vsh.VSHConfig(value_range="percentile"))
        fns["VSH percentile range, new"] = lambda: value_range(sparse_l, sparse_r, VSHConfig(value_range="percentile"))
    if "classical" in which:
        pair = synthetic_pair(np.random.default_rng(3), 480, 640, 192)
        cl, cr = render_stacks(pair, "mdes")
        for prune in (True, False):
            tag = "" if prune else " full range"
            base_cl = ab_classical.ClassicalBackbone(ab_classical.ClassicalConfig(prune_range=prune))
            new_cl = new_classical.ClassicalBackbone(new_classical.ClassicalConfig(prune_range=prune))
            fns[f"classical MDES 480x640 D=192{tag}, base"] = lambda b=base_cl: b.predict(cl, cr)
            fns[f"classical MDES 480x640 D=192{tag}, new"] = lambda b=new_cl: b.predict(cl, cr)
    if "lite" in which:
        import ab_lite_net
        import torch

        from levstereo_core.backbones import make_backbone

        new_net = make_backbone("lite", representation="mdes", weights="baseline").network.eval()
        base_net = ab_lite_net.LiteStereoNet(new_net.in_channels, new_net.max_disparity)
        base_net.load_state_dict(new_net.state_dict())
        base_net.eval()
        pair = synthetic_pair(np.random.default_rng(3), 480, 640, 192)
        ll, lr = (torch.from_numpy(s)[None] for s in render_stacks(pair, "mdes"))

        def forward(net):
            with torch.inference_mode():
                return net(ll, lr)

        fns[f"lite MDES 480x640 forward (torch {torch.get_num_threads()} threads), base"] = lambda: forward(base_net)
        fns[f"lite MDES 480x640 forward (torch {torch.get_num_threads()} threads), new"] = lambda: forward(new_net)
    return fns


def measure(base: str, rounds: int, which: list[str], compile_first: str) -> dict:
    """One process: both versions of every row, ``compile_first``'s kernels loaded first; per row the wall and
    process CPU seconds of every round."""
    sys.path.insert(0, ROOT)
    with tempfile.TemporaryDirectory() as folder:
        extract_baseline(base, folder)
        sys.path.insert(0, folder)
        fns = rows(which)
        pairs = [list(fns)[i:i + 2] for i in range(0, len(fns), 2)]  # (base, new) of each row
        for pair in pairs:  # compile (or load from numba's cache) and warm up, in the asked order
            for k in pair if compile_first == "base" else pair[::-1]:
                fns[k]()
                fns[k]()
        samples = {k: {"wall": [], "cpu": []} for k in fns}
        for round_index in range(rounds):
            for pair in pairs:
                for k in pair if round_index % 2 == 0 else pair[::-1]:  # which one runs first alternates
                    t0, c0 = time.perf_counter(), time.process_time()
                    fns[k]()
                    samples[k]["wall"].append(time.perf_counter() - t0)
                    samples[k]["cpu"].append(time.process_time() - c0)
    return samples


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--base", default="main", help="git ref of the baseline")
    parser.add_argument("--rounds", type=int, default=30, help="rounds per process (two processes)")
    parser.add_argument("--rows", default="bth,vsh,pct,classical,lite")
    parser.add_argument("--compile-first", choices=("base", "new"), help=argparse.SUPPRESS)  # one child process
    args = parser.parse_args()
    if args.compile_first:
        json.dump(measure(args.base, args.rounds, args.rows.split(","), args.compile_first), sys.stdout)
        return
    by_order = {}
    for first in ("base", "new"):
        out = subprocess.run([sys.executable, os.path.abspath(__file__), "--base", args.base, "--rounds",
                              str(args.rounds), "--rows", args.rows, "--compile-first", first],
                             check=True, capture_output=True, text=True).stdout
        by_order[first] = json.loads(out)
    print(f"baseline {args.base}, {args.rounds} rounds in each of two processes, load average "
          f"{os.getloadavg()[0]:.1f}")
    print("| row | wall median | wall p25 | process CPU median | wall median, base loaded first | "
          "wall median, new loaded first |\n|---|---:|---:|---:|---:|---:|")

    def both(k: str, what: str, stat) -> float:  # the mean of the two processes' statistics, in ms
        return 0.5e3 * (stat(by_order["base"][k][what]) + stat(by_order["new"][k][what]))

    for k in by_order["base"]:
        print(f"| {k} | {both(k, 'wall', np.median):.2f} ms | "
              f"{both(k, 'wall', lambda v: np.percentile(v, 25)):.2f} ms | {both(k, 'cpu', np.median):.2f} ms | "
              f"{np.median(by_order['base'][k]['wall']) * 1e3:.2f} ms | "
              f"{np.median(by_order['new'][k]['wall']) * 1e3:.2f} ms |")


if __name__ == "__main__":
    main()
