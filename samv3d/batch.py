"""Many scenes: ``samv3d map-batch SCENES -o OUT/``, one after another in this process or on Ray.

Each scene is mapped by :func:`samv3d.pipeline.run_map`, the code path of ``samv3d map``, into
``OUT/<name>/scene.ply`` + ``OUT/<name>/scene.map/``; the batch adds only scheduling, skipping,
retries and the summary (``OUT/batch.json``, ``batch.csv``, ``batch.md``).

Scheduling (:func:`run_batch`):

- **in-process** (no Ray, or ``ray=None``): the scenes one after another; the loaded models are
  kept between scenes (:mod:`samv3d.models.cache`);
- **Ray**: scenes whose backends are weight-free (RGB-D geometry with the geometric segmenter,
  the labels or the Point-SAM-style baseline) run as plain Ray tasks of ``cpus_per_scene``
  CPUs; scenes that need SAM-V or VGGT go to :class:`SceneWorker` actors (one per GPU, each
  holding ``gpus_per_scene`` GPUs), which load the weights once and take the next scene from
  the queue as soon as they are free.

Resuming: a scene whose ``scene.ply`` and ``scene.map/`` are complete, made with the same
options from the same input files (their SHA-256 in ``meta.json``), is skipped. A failing
scene is recorded with its one-line error and retried up to ``retries`` times (bad input and
missing weights are not retried: they would fail the same way again); the other scenes go on.
Ctrl-C stops the running scenes (each leaves its old output or none, never a mix), writes the
summary and exits 130; running the same command again picks up the remaining scenes.
"""

from __future__ import annotations

import collections
import contextlib
import csv
import dataclasses
import hashlib
import io
import json
import logging
import os
import platform
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

from samv3d.errors import InputError

__all__ = ["SceneJob", "read_scene_list", "completed_output", "needs_models", "map_one", "SceneWorker",
           "run_batch", "write_summary"]

log = logging.getLogger("samv3d")

#: files of OUT/ the batch itself writes
SUMMARY_FILES = ("batch.json", "batch.csv", "batch.md")


# --------------------------------------------------------------------------------------------
# the scene list
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class SceneJob:
    """One scene of a batch: its name (``OUT/<name>/``) and its input folder (absolute)."""

    name: str
    path: str


def _strip_comment(line: str) -> str:
    s = line.strip()
    if s.startswith("#"):
        return ""
    cut = s.find(" #")
    return (s if cut < 0 else s[:cut]).strip()


def read_scene_list(spec: str | Path, exclude: Sequence[str | Path] = ()) -> list[SceneJob]:
    """The scenes of ``SCENES``: a text file of scene folders (one a line, ``#`` comments,
    relative paths against the file's folder) or a folder whose sub-folders are scenes (hidden
    ones and the ``exclude`` folders, e.g. the batch's own output, left out).

    A listed folder that does not exist is kept: mapping it fails with its own message and the
    other scenes go on. Two scenes with one name (they would share ``OUT/<name>/``) are an error.
    """
    p = Path(spec)
    if not p.exists():
        raise InputError(f"{p}: does not exist (SCENES is a text file of scene folders or a folder of scene folders)")
    skip = {Path(e).resolve() for e in exclude}
    if p.is_dir():
        dirs = sorted((d for d in p.iterdir() if d.is_dir() and not d.name.startswith(".") and d.resolve() not in skip),
                      key=lambda d: d.name)
        if not dirs:
            raise InputError(f"{p}: no scene sub-folders (SCENES is a folder of scene folders or a text file listing them)")
        jobs = [SceneJob(d.name, str(d.resolve())) for d in dirs]
    else:
        try:
            text = p.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as e:
            raise InputError(f"{p}: cannot read the scene list ({e})") from None
        jobs = []
        for line in text.splitlines():
            s = _strip_comment(line)
            if not s:
                continue
            d = Path(os.path.expanduser(s))
            if not d.is_absolute():
                d = p.parent / d
            d = Path(os.path.abspath(d))
            jobs.append(SceneJob(d.name, str(d)))
        if not jobs:
            raise InputError(f"{p}: the scene list names no folder (one folder a line, # comments)")
    seen: dict[str, list[str]] = collections.defaultdict(list)
    for j in jobs:
        seen[j.name].append(j.path)
    dup = {k: v for k, v in seen.items() if len(v) > 1}
    if dup:
        name, paths = next(iter(sorted(dup.items())))
        raise InputError(f"{p}: {len(paths)} scenes are named {name!r} ({', '.join(paths[:3])}); "
                         "each scene writes OUT/<folder name>/, so folder names must be unique")
    bad = [j.name for j in jobs if j.name in SUMMARY_FILES or j.name in ("", ".", "..")]
    if bad:
        raise InputError(f"{p}: scene folder name {bad[0]!r} collides with the batch's own files")
    return jobs


# --------------------------------------------------------------------------------------------
# what a scene needs, whether it is done
# --------------------------------------------------------------------------------------------


def _jsonable(obj: Any) -> Any:
    from samv3d.atomic import json_default

    return json.loads(json.dumps(obj, default=json_default))


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


#: MapOptions fields that do not change what is written (a scene mapped with them is complete without)
_NOT_OUTPUT = ("force",)


def _output_options(doc):
    return {k: v for k, v in doc.items() if k not in _NOT_OUTPUT} if isinstance(doc, dict) else doc


def completed_output(job: SceneJob, out_dir: str | Path, opts) -> dict | None:
    """``meta.json`` of ``out_dir`` when it holds a complete ``samv3d map`` output of ``job``
    made with the same options from the same input files (sizes and SHA-256), else None."""
    out_dir = Path(out_dir)
    mdir = out_dir / "scene.map"
    if not ((out_dir / "scene.ply").is_file() and (mdir / "map.json").is_file() and (mdir / "meta.json").is_file()):
        return None
    try:
        meta = json.loads((mdir / "meta.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    if not isinstance(meta, dict) or meta.get("command") != "samv3d map":
        return None
    if _output_options(meta.get("options")) != _output_options(_jsonable(dataclasses.asdict(opts))):
        return None
    try:
        if Path(meta.get("input", "")).resolve() != Path(job.path).resolve():
            return None
    except OSError:
        return None
    inputs = meta.get("inputs") or []
    if not inputs:
        return None
    for rec in inputs:
        f = Path(job.path) / rec.get("path", "")
        try:
            if f.stat().st_size != rec.get("bytes") or _sha256(f) != rec.get("sha256"):
                return None
        except OSError:
            return None
    return meta


#: layouts that always carry depth and camera poses (others may be RGB only)
_RGBD_LAYOUTS = ("tum", "scannet", "7scenes")


def _folder_has_depth(path: Path) -> bool:
    """Whether the scene folder surely carries depth + poses (False when it cannot be told)."""
    try:
        from samv3d.io.detect import detect_layout

        layout = detect_layout(path)
    except (InputError, OSError):
        return True  # unreadable: it fails the same way wherever it runs, no model needed for that
    if layout in _RGBD_LAYOUTS:
        return True
    if layout == "samv3d":
        try:
            doc = json.loads((path / "cameras.json").read_text(encoding="utf-8"))
            frames = doc.get("frames") or []
            return bool(frames) and all(isinstance(f, dict) and f.get("depth") for f in frames)
        except (OSError, ValueError, AttributeError, TypeError):
            return True  # a broken cameras.json fails on load
    return False


def needs_models(job: SceneJob, opts) -> bool:
    """Whether mapping ``job`` with ``opts`` loads model weights (SAM-V or VGGT), so that it
    belongs in a model actor; decided as ``run_map`` would decide, without loading the scene."""
    from samv3d.pipeline import _weights_found
    from samv3d.segment.backends import BACKENDS, auto_order

    if opts.geometry == "vggt" or (opts.masks in BACKENDS and BACKENDS[opts.masks].checkpoints):
        return True
    if opts.masks == "auto":  # a backend with checkpoints that auto takes when they are found
        if any(b.checkpoints and not _weights_found(b.checkpoints, opts)[1] for b in auto_order()):
            return True
    # unsure means an actor: a weight-free scene costs nothing there, a VGGT scene in a plain
    # task would load the checkpoint for that one scene
    return opts.geometry == "auto" and not _folder_has_depth(Path(job.path))


# --------------------------------------------------------------------------------------------
# one scene: the unit of work of every engine
# --------------------------------------------------------------------------------------------


def _reset_peak_rss() -> bool:
    """Reset this process's peak RSS (Linux ``clear_refs``), so a worker that maps several
    scenes reports each scene's own peak."""
    try:
        with open("/proc/self/clear_refs", "w") as fh:
            fh.write("5")
        return True
    except OSError:
        return False


def _peak_rss_mb() -> float:
    try:
        with open("/proc/self/status") as fh:
            for line in fh:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024.0
    except (OSError, ValueError, IndexError):
        pass
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return r / 1024.0 if sys.platform != "darwin" else r / (1024.0 * 1024.0)


def _one_line(e: BaseException) -> str:
    msg = str(e).strip().splitlines()
    return msg[0] if msg else type(e).__name__


@contextlib.contextmanager
def _quiet_logs(quiet: bool):
    if not quiet:
        yield
        return
    old = log.level
    log.setLevel(logging.WARNING)
    try:
        yield
    finally:
        log.setLevel(old)


def map_one(job: SceneJob, out_root: str, opts, resume: bool = True, attempt: int = 1, quiet: bool = True) -> dict:
    """Map one scene into ``out_root/<name>/scene.ply`` with ``samv3d.pipeline.run_map`` (the
    ``samv3d map`` code path), or skip it when its output is complete; never raises for a scene
    that fails (the record says why), only for Ctrl-C.

    Returns a record: name, input, output, status (``ok`` | ``skipped`` | ``failed``), error
    (one line), retry (whether another attempt could succeed), attempt, wall_s, peak_rss_mb,
    objects, points, backends, worker (host, pid) and model_loads (loads done by this process).
    """
    from samv3d.errors import MissingWeightsError
    from samv3d.models import cache

    out_dir = Path(out_root) / job.name
    out = out_dir / "scene.ply"
    rec: dict[str, Any] = {
        "name": job.name, "input": job.path, "output": str(out), "status": None, "error": None, "retry": False,
        "attempt": attempt, "wall_s": None, "peak_rss_mb": None, "objects": None, "points": None, "backends": None,
        "worker": {"host": socket.gethostname(), "pid": os.getpid()},
    }
    t0 = time.perf_counter()
    if resume:
        meta = completed_output(job, out_dir, opts)
        if meta is not None:
            rec.update(status="skipped", objects=(meta.get("map") or {}).get("objects"),
                       points=(meta.get("map") or {}).get("points"), backends=_backends(meta.get("backends")),
                       wall_s=time.perf_counter() - t0, previous_wall_s=_previous_wall(meta))
            rec["model_loads"] = cache.stats()["loads"]
            return rec
    from samv3d.pipeline import run_map

    _reset_peak_rss()
    try:
        with _quiet_logs(quiet):
            res = run_map(job.path, out, dataclasses.replace(opts), progress=False)
    except KeyboardInterrupt:
        raise
    except MissingWeightsError as e:
        rec.update(status="failed", error=f"missing weights: {_one_line(e)}", retry=False)
    except InputError as e:
        rec.update(status="failed", error=_one_line(e), retry=False)
    except MemoryError:
        rec.update(status="failed", error="out of memory (MemoryError)", retry=True)
    except Exception as e:  # an internal error of one scene must not stop the batch
        rec.update(status="failed", error=f"{type(e).__name__}: {_one_line(e)}", retry=True)
    else:
        m = res.map
        rec.update(status="ok", objects=len(m.only_objects()), points=int(m.n_points), backends=_backends(res.meta.get("backends")))
    rec["wall_s"] = time.perf_counter() - t0
    rec["peak_rss_mb"] = round(_peak_rss_mb(), 1)
    rec["model_loads"] = cache.stats()["loads"]
    return rec


def _backends(doc) -> dict | None:
    if not isinstance(doc, dict):
        return None
    return {k: (v.get("choice") if isinstance(v, dict) else v) for k, v in doc.items()}


def _previous_wall(meta: dict) -> float | None:
    stages = meta.get("stages") or {}
    try:
        return float(sum(float(v.get("seconds", 0.0)) for v in stages.values()))
    except (TypeError, ValueError, AttributeError):
        return None


class SceneWorker:
    """A model worker (a Ray actor in ``map-batch``): keeps the SAM-V / VGGT weights it loads
    (:mod:`samv3d.models.cache`) and maps the scenes it is handed, one at a time.

    With ``gpus_per_scene`` GPUs Ray sets ``CUDA_VISIBLE_DEVICES`` to this actor's own GPU(s)
    before it starts, so ``--device cuda`` means that GPU.
    """

    def __init__(self, setup: str | None = None) -> None:
        from samv3d.models import cache

        if setup:
            _call(setup)
        cache.enable()
        self.scenes = 0

    def map(self, job: SceneJob, out_root: str, opts, resume: bool = True, attempt: int = 1) -> dict:
        self.scenes += 1
        rec = map_one(job, out_root, opts, resume, attempt)
        rec["worker"]["actor_scenes"] = self.scenes
        return rec

    def loads(self) -> dict:
        from samv3d.models import cache

        return {"pid": os.getpid(), **cache.stats()}


def _call(spec: str) -> None:
    """Call ``module:function`` (a worker set-up hook, e.g. to register model loaders)."""
    import importlib

    mod, _, fn = spec.partition(":")
    getattr(importlib.import_module(mod), fn or "setup")()


# --------------------------------------------------------------------------------------------
# the summary: OUT/batch.json, batch.csv, batch.md
# --------------------------------------------------------------------------------------------

_CSV_FIELDS = ("name", "status", "attempts", "wall_s", "peak_rss_mb", "objects", "points", "geometry", "masks",
               "engine", "worker", "error", "input", "output")


def _totals(records: list[dict], wall_s: float) -> dict:
    by = collections.Counter(r["status"] for r in records)
    ran = [r for r in records if r["status"] in ("ok", "failed") and r.get("wall_s") is not None]
    peaks = [r["peak_rss_mb"] for r in records if r.get("peak_rss_mb") is not None]
    return {
        "scenes": len(records),
        "ok": by.get("ok", 0), "skipped": by.get("skipped", 0), "failed": by.get("failed", 0),
        "pending": by.get("pending", 0) + by.get("running", 0), "interrupted": by.get("interrupted", 0),
        "objects": int(sum(r["objects"] or 0 for r in records if r["status"] in ("ok", "skipped"))),
        "wall_s": wall_s,
        "scene_seconds": float(sum(r["wall_s"] for r in ran)),
        "peak_rss_mb_max": max(peaks) if peaks else None,
    }


def write_summary(out_root: str | Path, doc: dict) -> None:
    """Write ``batch.json``, ``batch.csv`` and ``batch.md`` (each atomically)."""
    from samv3d.atomic import atomic_path, json_default

    out = Path(out_root)
    with atomic_path(out / "batch.json") as tmp:
        tmp.write_text(json.dumps(doc, indent=1, default=json_default), encoding="utf-8")
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(_CSV_FIELDS)
    for r in doc["scenes"]:
        b = r.get("backends") or {}
        worker = r.get("worker") or {}
        w.writerow([r["name"], r["status"], r.get("attempts", 0), _fmt(r.get("wall_s")), _fmt(r.get("peak_rss_mb"), 1),
                    _na(r.get("objects")), _na(r.get("points")), _na(b.get("geometry")), _na(b.get("masks")),
                    _na(r.get("engine")), f"{worker.get('host', '')}:{worker.get('pid', '')}" if worker else "",
                    r.get("error") or "", r["input"], r["output"]])
    with atomic_path(out / "batch.csv") as tmp:
        tmp.write_text(buf.getvalue(), encoding="utf-8")
    with atomic_path(out / "batch.md") as tmp:
        tmp.write_text(_markdown(doc), encoding="utf-8")


def _fmt(x, nd: int = 2) -> str:
    return "" if x is None else f"{float(x):.{nd}f}"


def _na(x) -> str:
    return "" if x is None else str(x)


def _markdown(doc: dict) -> str:
    t = doc["totals"]
    eng = doc["engine"]
    lines = [
        f"# samv3d map-batch: {t['scenes']} scenes",
        "",
        f"- status: {doc['status']}; engine: {eng['where']}",
        f"- ok {t['ok']}, skipped (already complete) {t['skipped']}, failed {t['failed']}, not run {t['pending'] + t['interrupted']}",
        f"- wall time {t['wall_s']:.1f} s; scene time {t['scene_seconds']:.1f} s; objects {t['objects']}; "
        f"largest peak memory {_fmt(t['peak_rss_mb_max'], 0) or '-'} MB",
        "",
        "| scene | status | attempts | wall s | peak MB | objects | geometry | masks | error |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in doc["scenes"]:
        b = r.get("backends") or {}
        err = (r.get("error") or "").replace("|", "\\|")
        lines.append(f"| {r['name']} | {r['status']} | {r.get('attempts', 0)} | {_fmt(r.get('wall_s'))} | "
                     f"{_fmt(r.get('peak_rss_mb'), 0)} | {_na(r.get('objects'))} | {_na(b.get('geometry'))} | "
                     f"{_na(b.get('masks'))} | {err} |")
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------------------------------------
# the batch
# --------------------------------------------------------------------------------------------


class _Book:
    """The batch's records, attempts and summary writes (shared by both engines)."""

    def __init__(self, jobs, out_root: Path, opts, engine: dict, retries: int, scenes_from: str, progress: bool):
        from tqdm import tqdm

        self.jobs = jobs
        self.out = out_root
        self.retries = retries
        self.t0 = time.perf_counter()
        self.records = {j.name: {"name": j.name, "input": j.path, "output": str(out_root / j.name / "scene.ply"),
                                 "status": "pending", "attempts": 0, "errors": [], "error": None} for j in jobs}
        self.doc = {
            "command": "samv3d map-batch", "scenes_from": scenes_from, "output": str(out_root), "status": "running",
            "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "finished": None, "engine": engine,
            "retries": retries, "options": _jsonable(dataclasses.asdict(opts)), "platform": platform.platform(),
        }
        self.bar = tqdm(total=len(jobs), unit="scene", desc="map-batch", disable=not progress, dynamic_ncols=True)
        self.write()

    def start(self, job: SceneJob, engine: str) -> None:
        r = self.records[job.name]
        r["status"] = "running"
        r["attempts"] += 1
        r["engine"] = engine
        self._postfix()

    def finish(self, job: SceneJob, rec: dict) -> bool:
        """Record one attempt's result; True when the scene should be tried again."""
        r = self.records[job.name]
        again = rec["status"] == "failed" and rec.get("retry") and r["attempts"] <= self.retries
        if rec["status"] == "failed":
            r["errors"].append(rec["error"])
        keep = {k: v for k, v in rec.items() if k not in ("retry", "attempt")}
        r.update(keep)
        if again:
            r["status"] = "pending"
            log.warning("%s: attempt %d failed (%s); retrying", job.name, r["attempts"], rec["error"])
        else:
            self.bar.update(1)
            if rec["status"] == "failed" and not self.bar.disable:
                self.bar.write(f"{job.name}: failed: {rec['error']}")
        self._postfix()
        self.write()
        return bool(again)

    def _postfix(self) -> None:
        c = collections.Counter(r["status"] for r in self.records.values())
        self.bar.set_postfix_str(f"running {c.get('running', 0)}, failed {c.get('failed', 0)}, skipped {c.get('skipped', 0)}")

    def write(self, status: str | None = None) -> dict:
        if status:
            self.doc["status"] = status
            self.doc["finished"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        recs = [self.records[j.name] for j in self.jobs]
        self.doc["totals"] = _totals(recs, time.perf_counter() - self.t0)
        self.doc["scenes"] = recs
        write_summary(self.out, self.doc)
        return self.doc

    def interrupted(self) -> dict:
        for r in self.records.values():
            if r["status"] in ("running", "pending"):
                r["status"] = "interrupted"
        self.bar.close()
        return self.write("interrupted")

    def close(self) -> dict:
        self.bar.close()
        return self.write("complete")


def run_batch(
    scenes: str | Path | Sequence[SceneJob],
    out_root: str | Path,
    opts=None,
    *,
    ray: str | None = "auto",
    cpus_per_scene: float = 1.0,
    gpus_per_scene: float | None = None,
    actors: int | None = None,
    retries: int = 1,
    resume: bool = True,
    progress: bool = True,
    worker_setup: str | None = None,
) -> dict:
    """Map every scene of ``scenes`` (a scene list / folder, or ``SceneJob`` s) into ``out_root``.

    Parameters
    ----------
    ray : "auto" | ADDRESS | None
        ``auto``: join ``RAY_ADDRESS`` or start a local Ray, or, when Ray is not installed, run
        the scenes one after another in this process (logged); an address joins that cluster;
        None runs in this process.
    cpus_per_scene, gpus_per_scene : Ray resources of one scene (``gpus_per_scene`` defaults
        to 1 with ``opts.device == "cuda"``, else 0); model actors hold them for their lifetime.
    actors : number of model actors (default: GPUs // gpus_per_scene, or 1 without GPUs).
    retries : further attempts of a scene that failed for a reason other than its input.
    resume : skip scenes whose outputs are complete for the same inputs and options.
    worker_setup : ``module:function`` every worker calls before its first scene.

    Returns the summary (``OUT/batch.json``'s content).
    """
    from samv3d.atomic import check_writable
    from samv3d.cluster import INSTALL_HINT, ray_available
    from samv3d.pipeline import MapOptions

    opts = opts or MapOptions()
    opts.validate()
    out = Path(os.path.abspath(out_root))
    check_writable(out / "batch.json")
    if isinstance(scenes, (str, Path)):
        jobs = read_scene_list(scenes, exclude=[out])
        scenes_from = str(scenes)
    else:
        jobs = list(scenes)
        scenes_from = "(list)"
    if cpus_per_scene <= 0:
        raise InputError(f"--cpus-per-scene must be > 0, got {cpus_per_scene}")
    if gpus_per_scene is None:
        gpus_per_scene = 1.0 if opts.device == "cuda" else 0.0
    if gpus_per_scene < 0:
        raise InputError(f"--gpus-per-scene must be >= 0, got {gpus_per_scene}")
    if retries < 0:
        raise InputError(f"--retries must be >= 0, got {retries}")
    if ray is not None and not ray_available():
        if ray != "auto":
            raise InputError(f"--ray {ray}: Ray is not installed ({INSTALL_HINT})")
        log.info("Ray is not installed (%s): mapping the %d scenes one after another in this process", INSTALL_HINT, len(jobs))
        ray = None
    if ray is None:
        return _run_in_process(jobs, out, opts, retries, resume, progress, scenes_from, worker_setup)
    return _run_ray(jobs, out, opts, ray, cpus_per_scene, gpus_per_scene, actors, retries, resume, progress,
                    scenes_from, worker_setup)


def _run_in_process(jobs, out: Path, opts, retries, resume, progress, scenes_from, worker_setup) -> dict:
    from samv3d.models import cache

    if worker_setup:
        _call(worker_setup)
    engine = {"kind": "in-process", "where": "this process, one scene after another", "pid": os.getpid()}
    book = _Book(jobs, out, opts, engine, retries, scenes_from, progress)
    was = cache.enabled()
    cache.enable()  # models loaded once for the whole batch
    try:
        for job in jobs:
            while True:
                book.start(job, "in-process")
                rec = map_one(job, str(out), opts, resume, book.records[job.name]["attempts"], quiet=True)
                if not book.finish(job, rec):
                    break
    except KeyboardInterrupt:
        book.interrupted()
        raise
    finally:
        if not was:
            cache.disable()
    doc = book.close()
    return doc


def _run_ray(jobs, out: Path, opts, address, cpus, gpus, n_actors, retries, resume, progress, scenes_from, worker_setup) -> dict:
    import ray as _ray

    from samv3d.cluster import connect

    session = connect(address)
    try:
        model_jobs = [j for j in jobs if needs_models(j, opts)]
        model_set = set(model_jobs)
        plain_jobs = [j for j in jobs if j not in model_set]
        if n_actors is None:
            if gpus > 0:
                n_actors = int(session.gpus // gpus)
                if model_jobs and n_actors < 1:
                    raise InputError(f"--gpus-per-scene {gpus:g}: the Ray cluster ({session.where}) has "
                                     f"{session.gpus:g} GPUs; use --device cpu or --gpus-per-scene 0")
            else:
                n_actors = 1
        n_actors = max(1, min(int(n_actors), len(model_jobs))) if model_jobs else 0
        if session.cpus < cpus:
            raise InputError(f"--cpus-per-scene {cpus:g}: the Ray cluster ({session.where}) has {session.cpus:g} CPUs")
        engine = {
            "kind": "ray", "where": session.where, "address": session.address, "started_here": session.started_here,
            "resources": {k: v for k, v in session.resources.items() if k in ("CPU", "GPU", "memory")},
            "cpus_per_scene": cpus, "gpus_per_scene": gpus, "actors": n_actors,
            "model_scenes": len(model_jobs), "task_scenes": len(plain_jobs),
        }
        log.info("Ray: %s (%g CPUs, %g GPUs); %d scenes as tasks, %d in %d model actor(s)", session.where,
                 session.cpus, session.gpus, len(plain_jobs), len(model_jobs), n_actors)
        book = _Book(jobs, out, opts, engine, retries, scenes_from, progress)
        task = _ray.remote(num_cpus=cpus, num_gpus=0, max_retries=0)(_task_map)
        actor_cls = _ray.remote(num_cpus=cpus, num_gpus=gpus, max_restarts=0, max_task_retries=0)(SceneWorker)
        plain = collections.deque(plain_jobs)
        models = collections.deque(model_jobs)
        inflight: dict = {}  # ref -> (job, actor or None)
        idle: list = []
        live: list = []
        load_report: dict = {}
        try:
            while plain or models or inflight:
                cap = max(1, int(session.cpus // cpus))
                n_tasks = sum(1 for _, a in inflight.values() if a is None)
                while plain and n_tasks < cap:
                    job = plain.popleft()
                    book.start(job, "ray task")
                    ref = task.remote(job, str(out), opts, resume, book.records[job.name]["attempts"], worker_setup)
                    inflight[ref] = (job, None)
                    n_tasks += 1
                while models and (idle or len(live) < n_actors):
                    if not idle:
                        a = actor_cls.remote(worker_setup)
                        live.append(a)
                        idle.append(a)
                    a = idle.pop()
                    job = models.popleft()
                    book.start(job, "ray actor")
                    inflight[a.map.remote(job, str(out), opts, resume, book.records[job.name]["attempts"])] = (job, a)
                ready, _ = _ray.wait(list(inflight), num_returns=1, timeout=1.0)
                for ref in ready:
                    job, actor = inflight.pop(ref)
                    try:
                        rec = _ray.get(ref)
                    except _ray.exceptions.RayActorError as e:
                        rec = _died(job, out, e, "model worker died")
                        live.remove(actor)
                        actor = None
                    except _ray.exceptions.RayError as e:  # worker crashed, killed for memory, ...
                        rec = _died(job, out, e, "worker died")
                    if actor is not None:
                        idle.append(actor)
                        load_report[str(actor._actor_id.hex())] = rec.get("model_loads")
                    rec.setdefault("worker", {})
                    if actor is not None:
                        rec["worker"]["actor"] = actor._actor_id.hex()
                    if book.finish(job, rec):
                        (models if job in model_set else plain).append(job)
            book.doc["engine"]["model_loads"] = load_report
        except KeyboardInterrupt:
            for ref, (job, actor) in list(inflight.items()):
                if actor is None:
                    _ray.cancel(ref)
            deadline = time.time() + 10.0
            tasks = [r for r, (_, a) in inflight.items() if a is None]
            while tasks and time.time() < deadline:
                done, tasks = _ray.wait(tasks, num_returns=len(tasks), timeout=0.5)
            for r in tasks:
                _ray.cancel(r, force=True)
            for a in live:
                _ray.kill(a)
            book.doc["engine"]["model_loads"] = load_report
            book.interrupted()
            raise
        for a in live:
            _ray.kill(a)
        return book.close()
    finally:
        session.close()


def _task_map(job, out_root, opts, resume, attempt, setup):
    """A Ray task: one weight-free scene (``map_one``)."""
    global _SETUP_DONE
    if setup and not _SETUP_DONE:
        _call(setup)
        _SETUP_DONE = True
    return map_one(job, out_root, opts, resume, attempt)


_SETUP_DONE = False


def _died(job: SceneJob, out: Path, e: BaseException, what: str) -> dict:
    return {"name": job.name, "input": job.path, "output": str(out / job.name / "scene.ply"), "status": "failed",
            "error": f"{what}: {type(e).__name__}: {_one_line(e)}", "retry": True, "wall_s": None, "peak_rss_mb": None,
            "objects": None, "points": None, "backends": None, "worker": {}}
