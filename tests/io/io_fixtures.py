"""Helpers for the scene-folder tests: random rigid poses, tiny images, matrix text files."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np


def rotation(rng: np.random.Generator) -> np.ndarray:
    """A random proper rotation (QR of a Gaussian matrix, sign-fixed)."""
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q @ np.diag(np.sign(np.diag(r)))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


def rigid(rng: np.random.Generator) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rotation(rng)
    T[:3, 3] = rng.uniform(-2, 2, 3)
    return T


def write_matrix(path: Path, M: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(" ".join(f"{v:.12g}" for v in row) for row in np.asarray(M)) + "\n")


def write_color(path: Path, h: int, w: int, seed: int) -> np.ndarray:
    """Write a smooth colour image (survives JPEG) and return it as RGB."""
    path.parent.mkdir(parents=True, exist_ok=True)
    yy, xx = np.mgrid[0:h, 0:w]
    rgb = np.stack([(xx * 255 // max(w - 1, 1)), (yy * 255 // max(h - 1, 1)), np.full_like(xx, (seed * 40) % 256)], -1).astype(np.uint8)
    assert cv2.imwrite(str(path), rgb[:, :, ::-1].copy())
    return rgb


def write_depth_u16(path: Path, raw: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert raw.dtype == np.uint16
    assert cv2.imwrite(str(path), raw)


def inv(T: np.ndarray) -> np.ndarray:
    return np.linalg.inv(T)
