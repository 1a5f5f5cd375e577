"""Build the TUM fr1/rpy "slow30" capture: the N frames of lowest angular speed, as a TUM folder.

fr1/rpy turns fast (up to ~1.5 rad/s); most of its frames are motion-blurred and their depth and
colour are out of step. This picks, from the colour frames that have a depth frame (``associate``,
20 ms) and a ground-truth pose within 20 ms, the ``--count`` frames (default 30) of lowest angular
speed, greedily, each at least ``--gap`` frames (default 6) from every frame already picked. The
angular speed of frame i is the rotation angle between the poses (slerp-interpolated at the colour
timestamps) of frames i-2 and i+2, divided by their time apart.

It writes a TUM-layout folder (``rgb.txt``, ``depth.txt``, ``groundtruth.txt`` cut to the rows
within 50 ms of the picked frames, ``rgb/``, ``depth/`` as hard links, or copies across file
systems) that ``samv3d map`` reads like the original sequence::

    python benchmarks/make_tum_subset.py /work/data/tum/rgbd_dataset_freiburg1_rpy \\
        /work/data/tum/rgbd_dataset_freiburg1_rpy_slow30

Data: TUM RGB-D benchmark (Sturm et al., IROS 2012), CC BY 4.0,
https://cvg.cit.tum.de/data/datasets/rgbd-dataset; a public copy of fr1/rpy is the ``data/`` folder
of the GitHub repository jmstark/gpu_odometry. Nothing of it is committed here except the test
fixture ``tests/data/tum_fr1_rpy_mini`` (its attribution file says which frames).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from samv3d.io.tum import associate  # noqa: E402


def read_rows(path: Path) -> list[list[str]]:
    return [ln.split() for ln in path.read_text().splitlines() if ln.strip() and not ln.startswith("#")]


def angular_speed(t: np.ndarray, t_gt: np.ndarray, q_gt: np.ndarray, k: int = 2) -> np.ndarray:
    """rad/s at each time of ``t`` (sorted): angle between the slerped poses k samples apart."""
    rot = Slerp(t_gt, Rotation.from_quat(q_gt))(np.clip(t, t_gt[0], t_gt[-1]))
    n = len(t)
    i = np.arange(n)
    lo, hi = np.clip(i - k, 0, n - 1), np.clip(i + k, 0, n - 1)
    return (rot[lo].inv() * rot[hi]).magnitude() / np.maximum(t[hi] - t[lo], 1e-6)


def pick_slowest(speed: np.ndarray, count: int, gap: int) -> np.ndarray:
    """Indices (sorted) of the ``count`` slowest samples, greedily, each >= ``gap`` from the others."""
    taken = np.zeros(len(speed), dtype=bool)
    picked: list[int] = []
    for i in np.argsort(speed, kind="stable"):
        if len(picked) == count:
            break
        if not taken[max(0, i - gap + 1): i + gap].any():
            picked.append(int(i))
            taken[i] = True
    return np.sort(np.asarray(picked, dtype=np.int64))


def link(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("sequence", type=Path, help="a TUM RGB-D sequence folder (rgb.txt, depth.txt, groundtruth.txt)")
    ap.add_argument("out", type=Path, help="new folder to write (must not exist)")
    ap.add_argument("--count", type=int, default=30)
    ap.add_argument("--gap", type=int, default=6)
    args = ap.parse_args(argv)
    seq, out = args.sequence, args.out
    if out.exists():
        raise SystemExit(f"{out}: exists; remove it or pick another name")
    rgb, dep = read_rows(seq / "rgb.txt"), read_rows(seq / "depth.txt")
    gt = np.array([[float(x) for x in r] for r in read_rows(seq / "groundtruth.txt")])
    t_rgb = np.array([float(r[0]) for r in rgb])
    t_dep = np.array([float(r[0]) for r in dep])
    di = associate(t_rgb, t_dep, 0.02)
    j = np.searchsorted(gt[:, 0], t_rgb).clip(1, len(gt) - 1)
    dt_gt = np.minimum(np.abs(gt[j, 0] - t_rgb), np.abs(gt[j - 1, 0] - t_rgb))
    ok = np.flatnonzero((di >= 0) & (dt_gt <= 0.02))
    speed = angular_speed(t_rgb[ok], gt[:, 0], gt[:, 4:8])
    sel = ok[pick_slowest(speed, args.count, args.gap)]
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    head = f"# {len(sel)} slowest-turning frames of {seq.name} (benchmarks/make_tum_subset.py)\n"
    with open(tmp / "rgb.txt", "w") as f:
        f.write(head + "# timestamp filename\n")
        for i in sel:
            f.write(" ".join(rgb[i]) + "\n")
            link(seq / rgb[i][1], tmp / rgb[i][1])
    with open(tmp / "depth.txt", "w") as f:
        f.write(head + "# timestamp filename\n")
        for i in sel:
            row = dep[di[i]]
            f.write(" ".join(row) + "\n")
            link(seq / row[1], tmp / row[1])
    keep = np.min(np.abs(gt[:, :1] - t_rgb[sel][None, :]), axis=1) <= 0.05
    lines = [ln for ln, k in zip(read_rows(seq / "groundtruth.txt"), keep) if k]
    (tmp / "groundtruth.txt").write_text(head + "# timestamp tx ty tz qx qy qz qw\n"
                                         + "".join(" ".join(r) + "\n" for r in lines))
    tmp.rename(out)
    print(f"wrote {out}: {len(sel)} frames, angular speed {speed.min():.3f}-"
          f"{np.sort(speed)[len(sel) - 1]:.3f} rad/s (sequence median {np.median(speed):.3f})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
