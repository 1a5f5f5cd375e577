"""write_renders renders only what is asked: a bounded, evenly spaced sample of the input frames
by default, every frame on request; overlays are built from the frame renders (the same images as
rendering them again); the palette is computed once; the orbit gif is streamed."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from viz.views import sample_frames, write_renders


@pytest.fixture(scope="module")
def fused(synth_small):
    from mapping.config import FuseConfig
    from mapping.fuse import fuse

    sc = synth_small.scene
    m = fuse(sc.geometry, sc.label_tracks(), sc.frames, fuse_config=FuseConfig(voxel_size=0.008))
    photos = dict(zip(sc.frames.names, sc.frames.images))
    return m, photos


def test_sample_frames():
    assert sample_frames(30, 12) == [0, 3, 5, 8, 11, 13, 16, 18, 21, 24, 26, 29]
    assert sample_frames(5, 12) == [0, 1, 2, 3, 4] and sample_frames(5, None) == [0, 1, 2, 3, 4]
    assert sample_frames(480, 12)[-1] == 479 and len(sample_frames(480, 12)) == 12
    assert sample_frames(7, 0) == [] and sample_frames(7, 1) == [0]


def _pngs(d):
    return {p.stem: np.asarray(Image.open(p)) for p in sorted(d.glob("*.png"))}


def test_sample_overlays_equal_rerendered_ones(fused, tmp_path, monkeypatch):
    m, photos = fused
    names = list(m.frame_names)
    # a sample of 2 of the 4 frames: frames 0 and 3, and their overlays, from one render each
    import viz.render as vr

    calls = []
    real = vr.render_instance_map

    def counting(*a, **kw):
        calls.append(kw.get("colors") is not None)
        return real(*a, **kw)

    monkeypatch.setattr("viz.views.render_instance_map", counting)
    monkeypatch.setattr("viz.render.render_instance_map", counting)  # what reprojection_overlay calls
    got = write_renders(m, tmp_path / "a", views=0, frames=2, photos=photos, progress=False)
    assert len(calls) == 2 and all(calls)  # one render per sampled frame, palette passed in
    fr, ov = _pngs(tmp_path / "a" / "frames"), _pngs(tmp_path / "a" / "overlays")
    assert sorted(fr) == sorted(ov) == sorted([names[0], names[3]])
    assert (tmp_path / "a" / "frames_sheet.png").is_file() and (tmp_path / "a" / "overlays_sheet.png").is_file()
    assert len(got) == 6
    # the reference: overlays rendered on their own (no frame renders)
    monkeypatch.undo()
    write_renders(m, tmp_path / "b", views=0, frames=False, photos=photos, progress=False)
    ref = _pngs(tmp_path / "b" / "overlays")
    assert len(ref) == 4
    for k in ov:
        np.testing.assert_array_equal(ov[k], ref[k])
    # "all": every frame, and the frame renders equal those of a one-frame request
    write_renders(m, tmp_path / "c", views=0, frames="all", progress=False)
    allf = _pngs(tmp_path / "c" / "frames")
    assert sorted(allf) == sorted(names)
    for k in fr:
        np.testing.assert_array_equal(fr[k], allf[k])
    # a callable photo source (read one at a time) gives the same overlays
    write_renders(m, tmp_path / "d", views=0, frames=2, photos=photos.get, progress=False)
    for k, v in _pngs(tmp_path / "d" / "overlays").items():
        np.testing.assert_array_equal(v, ov[k])


def test_orbit_gif_streams_the_pngs(fused, tmp_path):
    m, _ = fused
    write_renders(m, tmp_path, views=5, size=(60, 80), gif=True, progress=False)
    g = Image.open(tmp_path / "orbit.gif")
    assert g.n_frames == 5 and g.size == (80, 60)
    for i in range(5):
        g.seek(i)
        png = np.asarray(Image.open(tmp_path / f"orbit_{i:03d}.png")).astype(int)
        # a 256-colour adaptive palette per frame: close to the PNG
        assert np.abs(np.asarray(g.convert("RGB")).astype(int) - png).mean() < 3.0


def test_orbit_views_frame_the_objects(fused):
    # every orbit view: the objects' points fill about 85 % of the image on their binding axis,
    # centred; also for objects in an L shape whose box is mostly empty (a room's)
    from viz.views import orbit_for_map

    m, _ = fused
    for imap in (m, _l_shaped(m)):
        cams = orbit_for_map(imap, 6, (120, 160))
        P = np.asarray(imap.xyz, np.float64)[np.asarray(imap.instance) > 0]
        for i in range(len(cams)):
            uv, z = cams.project(P, i)
            assert (z > 0).all()
            lo, hi = np.quantile(uv, [0.002, 0.998], axis=0)
            fill = max((hi[0] - lo[0]) / 160, (hi[1] - lo[1]) / 120)
            assert 0.78 <= fill <= 0.9, (i, fill)
            c = (lo + hi) / 2
            assert abs(c[0] - 79.5) < 8 and abs(c[1] - 59.5) < 6, (i, c)


def _l_shaped(m):
    # the same map with its objects moved apart along two axes: most of their box is empty
    from mapping.instance_map import InstanceMap

    xyz = np.asarray(m.xyz, np.float64).copy()
    inst = np.asarray(m.instance)
    ids = [o.id for o in m.objects]
    xyz[inst == ids[0]] += (1.0, 0.0, 0.0)
    xyz[inst == ids[1]] += (0.0, 1.0, 0.0)
    out = InstanceMap.from_points(xyz, np.asarray(m.rgb), inst, voxel_size=m.voxel_size)
    out.cameras = m.cameras
    return out


def test_files_do_not_depend_on_the_thread_count(fused, tmp_path, monkeypatch):
    """Views render and PNGs encode on worker threads: the same files, listed in the same order,
    with one thread and with three."""
    m, photos = fused
    got = {}
    for t in ("1", "3"):
        monkeypatch.setenv("SAMV3D_THREADS", t)
        paths = write_renders(m, tmp_path / t, views=3, frames="all", topdown=True, gif=True, photos=photos, progress=False)
        got[t] = ([p.relative_to(tmp_path / t) for p in paths], {p.relative_to(tmp_path / t): p.read_bytes() for p in paths})
    assert got["1"][0] == got["3"][0] and len(got["1"][0]) > 10
    assert got["1"][1] == got["3"][1]
