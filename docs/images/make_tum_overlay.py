"""Regenerate ``tum_fr1_rpy_geometric.png`` (the README's real-capture figure) from a map of the
TUM fr1/rpy slow30 capture:

    samv3d map rgbd_dataset_freiburg1_rpy_slow30 -o OUT/scene.ply
    python docs/images/make_tum_overlay.py OUT/scene.map rgbd_dataset_freiburg1_rpy_slow30

Frames 5, 20 and 29 at half size: objects in colour with their map ids, structure grey.
"""

import json
import sys
from pathlib import Path

import cv2
import numpy as np


def main() -> None:
    mdir, cap = Path(sys.argv[1]), Path(sys.argv[2])
    m = json.loads((mdir / "map.json").read_text())
    kind = {o["id"]: o.get("kind", "object") for o in m["objects"]}
    names = m["frame_names"]
    hsv = np.stack([np.random.default_rng(7).integers(0, 180, max(kind) + 2), np.full(max(kind) + 2, 200),
                    np.full(max(kind) + 2, 230)], 1).astype(np.uint8)
    pal = cv2.cvtColor(hsv[None], cv2.COLOR_HSV2BGR)[0]
    panels = []
    for f in (5, 20, 29):
        rgb = cv2.imread(str(cap / "rgb" / f"{names[f]}.png"))
        lab = cv2.imread(str(mdir / "masks" / f"{names[f]}.png"), cv2.IMREAD_UNCHANGED).astype(np.int64)
        col = pal[np.minimum(lab, len(pal) - 1)]
        st = np.isin(lab, [k for k, v in kind.items() if v == "structure"])
        col[st] = 140
        a = np.where((lab > 0)[..., None], 0.55, 0.0)
        img = (rgb * (1 - a) + col * a).astype(np.uint8)
        ob = (lab > 0) & ~st
        edge = np.zeros(lab.shape, bool)  # outlines of objects only
        edge[:-1] |= (lab[:-1] != lab[1:]) & (ob[:-1] | ob[1:])
        edge[:, :-1] |= (lab[:, :-1] != lab[:, 1:]) & (ob[:, :-1] | ob[:, 1:])
        img[edge] = 255
        img = cv2.resize(img, (320, 240), interpolation=cv2.INTER_AREA)
        small = cv2.resize(lab, (320, 240), interpolation=cv2.INTER_NEAREST)
        for k in np.unique(small):
            if k == 0 or kind.get(int(k)) != "object" or (small == k).sum() < 300:
                continue
            ys, xs = np.nonzero(small == k)
            cv2.putText(img, str(k), (int(np.median(xs)) - 6, int(np.median(ys)) + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                        (255, 255, 255), 1, cv2.LINE_AA)
        cv2.putText(img, f"f{f}", (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
        panels.append(img)
    cv2.imwrite(str(Path(__file__).with_name("tum_fr1_rpy_geometric.png")), np.concatenate(panels, 1))


if __name__ == "__main__":
    main()
