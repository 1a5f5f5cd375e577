"""One local Ray session for the map-batch / eval-benchmark Ray tests, run by
``tests/batch/test_batch_ray.py`` as ``unshare -n python ray_session.py WORK``: inside a network
namespace that has only the loopback interface, so the only address Ray can bind is 127.0.0.1
(Ray's GCS and raylet otherwise bind the machine's interface address even when told 127.0.0.1).

It reads ``WORK/spec.json``, starts ``ray.init(num_cpus=2)`` once, runs every scenario on it and
writes ``WORK/result.json``; the tests assert on that file and the outputs under ``WORK``.
Scenarios: (1) four scenes + one corrupt one as Ray tasks; (2) resume: Ctrl-C (SIGINT) once the
first scene is done, then the same batch again; (3) the model-actor path with the tiny golden
models, and the same scenes mapped alone in this process for reference; (4) ``samv3d
eval-benchmark --ray ADDRESS`` (a CLI process joining this cluster) and without ``--ray``.
"""

from __future__ import annotations

import dataclasses
import fcntl
import json
import os
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import traceback
from pathlib import Path


def loopback_up() -> None:
    """``ip link set lo up`` without iproute2 (SIOCGIFFLAGS / SIOCSIFFLAGS)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        ifr = fcntl.ioctl(s, 0x8913, struct.pack("16sH14x", b"lo", 0))
        flags = struct.unpack("16sH14x", ifr)[1]
        fcntl.ioctl(s, 0x8914, struct.pack("16sH14x", b"lo", flags | 0x1))
    finally:
        s.close()


def interfaces() -> list[str]:
    """This network namespace's interfaces (``/proc/self/net/dev``; ``/sys/class/net`` shows
    the namespace sysfs was mounted in)."""
    lines = Path("/proc/self/net/dev").read_text().splitlines()[2:]
    return sorted(line.split(":")[0].strip() for line in lines if ":" in line)


def listening() -> list[str]:
    """Local addresses of this namespace's listening TCP sockets (``/proc/net/tcp{,6}``)."""
    out = []
    for name, v6 in (("tcp", False), ("tcp6", True)):
        try:
            lines = Path(f"/proc/self/net/{name}").read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            parts = line.split()
            if len(parts) < 4 or parts[3] != "0A":  # 0A = LISTEN
                continue
            addr, port = parts[1].split(":")
            raw = bytes.fromhex(addr)
            if v6:
                words = b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4))
                ip = socket.inet_ntop(socket.AF_INET6, words)
            else:
                ip = socket.inet_ntop(socket.AF_INET, raw[::-1])
            out.append(f"{ip}:{int(port, 16)}")
    return sorted(set(out))


def _interrupt_when_first_done(batch_json: Path, stop: threading.Event, log: dict) -> None:
    while not stop.is_set():
        try:
            doc = json.loads(batch_json.read_text())
            if doc["totals"]["ok"] >= 1:
                log["done_at_interrupt"] = [r["name"] for r in doc["scenes"] if r["status"] == "ok"]
                os.kill(os.getpid(), signal.SIGINT)
                return
        except (OSError, ValueError, KeyError):
            pass
        time.sleep(0.02)


def main(work: Path) -> None:
    # Ctrl-C as in a terminal: a parent that ignores SIGINT (a CI step started with ``&`` by a
    # non-interactive shell) passes SIG_IGN on, and Python then installs no KeyboardInterrupt
    # handler, so the resume scenario's self-sent SIGINT would do nothing
    signal.signal(signal.SIGINT, signal.default_int_handler)
    spec = json.loads((work / "spec.json").read_text())
    res: dict = {"steps": {}}
    loopback_up()
    res["interfaces"] = interfaces()
    import ray

    from samv3d.batch import run_batch
    from samv3d.pipeline import MapOptions, run_map

    t = time.perf_counter()
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    res["steps"]["ray_start"] = time.perf_counter() - t
    res["listen_start"] = listening()
    address = ray.get_runtime_context().gcs_address
    res["address"] = address

    opts = MapOptions(**spec["options"])
    # (1) four scenes + a corrupt one, as tasks
    t = time.perf_counter()
    res["batch"] = run_batch(spec["scenes"], work / "out_ray", opts, ray="auto", progress=False)
    res["steps"]["batch"] = time.perf_counter() - t

    # (2) resume: Ctrl-C once the first scene is done (one scene at a time), then again
    t = time.perf_counter()
    out = work / "out_resume"
    stop = threading.Event()
    info: dict = {}
    th = threading.Thread(target=_interrupt_when_first_done, args=(out / "batch.json", stop, info), daemon=True)
    th.start()
    try:
        run_batch(spec["resume_scenes"], out, opts, ray="auto", cpus_per_scene=2, progress=False)
        info["interrupted"] = False
    except KeyboardInterrupt:
        info["interrupted"] = True
    stop.set()
    info["after_interrupt"] = json.loads((out / "batch.json").read_text())
    info["leftovers"] = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.name.startswith("."))
    info["complete_at_interrupt"] = {d.name: [(d / "scene.ply").is_file(), (d / "scene.map" / "meta.json").is_file()]
                                     for d in out.iterdir() if d.is_dir()}
    info["meta_mtimes"] = {d.name: (d / "scene.map" / "meta.json").stat().st_mtime_ns
                           for d in out.iterdir() if (d / "scene.map" / "meta.json").is_file()}
    info["rerun"] = run_batch(spec["resume_scenes"], out, opts, ray="auto", cpus_per_scene=2, progress=False)
    info["meta_mtimes_after"] = {d.name: (d / "scene.map" / "meta.json").stat().st_mtime_ns
                                 for d in out.iterdir() if (d / "scene.map" / "meta.json").is_file()}
    info["leftovers_after"] = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.name.startswith("."))
    res["resume"] = info
    res["steps"]["resume"] = time.perf_counter() - t

    # (3) model actors with the tiny golden models; then each scene alone in this process
    if spec.get("model_scenes"):
        t = time.perf_counter()
        mopts = MapOptions(**spec["model_options"])
        res["actors"] = run_batch(spec["model_scenes"], work / "out_actors", mopts, ray="auto", actors=2,
                                  worker_setup="_tiny_models:setup", progress=False)
        res["steps"]["actors"] = time.perf_counter() - t
        t = time.perf_counter()
        import _tiny_models
        import torch

        _tiny_models.setup()
        # as in the actors (Ray sets OMP_NUM_THREADS to a task's CPUs): torch's CPU kernels
        # differ in the last float32 bits between thread counts
        torch.set_num_threads(1)
        os.environ["SAMV3D_TEST_LOADS"] = str(work / "loads_alone.txt")
        for line in Path(spec["model_scenes"]).read_text().splitlines()[:: spec.get("alone_every", 1)]:
            d = Path(line.strip())
            run_map(d, work / "alone_models" / d.name / "scene.ply", dataclasses.replace(mopts), progress=False)
        res["steps"]["models_alone"] = time.perf_counter() - t

    # (4) eval-benchmark: a CLI process joining this cluster with --ray ADDRESS, and sequential
    t = time.perf_counter()
    ev = spec["eval"]
    base = [sys.executable, "-m", "samv3d", "eval-benchmark", ev["root"], "--split", "scannetpp", "--method", "m",
            "--pred-root", ev["preds"], "--no-plot", "-q"]
    r1 = subprocess.run(base + ["-o", str(work / "eval_ray"), "--ray", address], capture_output=True, text=True, timeout=300)
    r2 = subprocess.run(base + ["-o", str(work / "eval_seq")], capture_output=True, text=True, timeout=300)
    res["eval"] = {"ray_rc": r1.returncode, "ray_err": r1.stderr[-2000:], "seq_rc": r2.returncode, "seq_err": r2.stderr[-2000:]}
    res["steps"]["eval"] = time.perf_counter() - t

    res["listen_end"] = listening()
    t = time.perf_counter()
    ray.shutdown()
    res["steps"]["ray_shutdown"] = time.perf_counter() - t
    (work / "result.json").write_text(json.dumps(res, indent=1))


if __name__ == "__main__":
    w = Path(sys.argv[1])
    try:
        main(w)
    except BaseException:
        (w / "error.txt").write_text(traceback.format_exc())
        raise
