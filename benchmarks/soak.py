"""Soak test of sharded evaluation: SIGKILL the run at seeded random points, resume,
inject backend failures and a worker crash; count episodes lost or duplicated (must
be 0) and compare the final files with an undisturbed single-process run (must match).

    .venv/bin/python benchmarks/soak.py                 # tiny random model, ~2-4 min
    .venv/bin/python benchmarks/soak.py --no-server     # skip the loopback-server part
    .venv/bin/python benchmarks/soak.py --model embedded --limit 4 --kills 2

Parts:
  hf      each Ray worker loads the model itself; FaultPlan wraps it: 10% of calls
          raise InjectedFault and are retried (RetryingBackend), and shard 0's first
          worker SIGKILLs itself at a seeded call.
  server  one `dvvln serve`-style loopback server (dvvln.llm.server) answering a
          seeded 10% of requests with 503; every worker's OpenAI-compatible client
          retries them. Skipped when dvvln.llm.server is not installed.
In both the driver (a subprocess with its own local Ray cluster) is SIGKILLed
(whole process group) ``--kills`` times, each after a seeded 1-3 newly finished
episodes plus a seeded delay, and then run to completion.

With the tiny random model, DigestAnswers maps its text to well-formed answers chosen
by a hash of that text, so a resumed or retried call that sampled anything
differently would change trajectories. The HF backend runs in fp32 with one prompt per
forward pass: with bf16 autocast, and rarely even in fp32, its samples depend on which
prompts share a padded batch (see docs/scaling.md), which would make the comparison
fail for reasons unrelated to fault tolerance.
Exit status 1 when any check fails.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve()
COMPARED = ("episodes", "SR", "SPL", "NE", "OSR", "nDTW", "SDTW", "CLS", "decisions", "decision_flags", "ended_by")


def build_data(workdir: Path, seed: int) -> Path:
    """The tiny synthetic world when dvvln.world has it, else a hand-built line world."""
    root = workdir / "world"
    if (root / "matterport" / "connectivity").is_dir():
        return root
    try:
        from dvvln.world import WorldConfig, build_world
    except ImportError:
        build_world = None
    if build_world is not None:
        build_world(root, seed, WorldConfig.tiny())
        return root
    sys.path.insert(0, str(HERE.parent.parent))
    from tests.conftest import LINE_EDGES, LINE_NODES, write_connectivity

    write_connectivity(root / "matterport" / "connectivity", "scanA", LINE_NODES, LINE_EDGES)
    (root / "matterport" / "connectivity" / "scans.txt").write_text("scanA\n")
    paths = [(["A", "B", "C", "D"], 0.0), (["E", "B", "A"], 4.71238898), (["D", "C", "B", "E"], 3.14159265)]
    words = ["sofa", "door", "lamp", "plant", "window", "table"]
    r2r = [{"scan": "scanA", "path_id": i, "path": p, "heading": h, "distance": 2.0 * (len(p) - 1),
            "instructions": [f"Walk past the {words[(i + j) % 6]} and stop by the {words[(i + 2 * j) % 6]}." for j in range(6)]}
           for i, (p, h) in enumerate(paths)]
    (root / "R2R").mkdir(parents=True)
    for split in ("val_seen", "val_unseen"):
        (root / "R2R" / f"R2R_{split}.json").write_text(json.dumps(r2r))
    return root


def settings_for(args):
    from dvvln.eval.setup import EvalSettings

    return EvalSettings(dataset="r2r", split=args.split, limit=args.limit, selector=args.selector, K=args.K, P=args.P,
                        R=args.R, seed=args.seed, batch_episodes=args.batch_episodes, max_new_tokens=args.max_new_tokens)


def hf_options() -> dict:
    """fp32 and one prompt per forward pass: the HF backend is then exactly
    batch-invariant, so disturbed and undisturbed runs must agree bit for bit."""
    return {"autocast": False, "batch_size": 1}


# ----------------------------------------------------------------------- child


def child(config_path: str) -> None:
    """One sharded run (the process the parent kills)."""
    from dvvln.eval.distributed import run_sharded
    from dvvln.eval.faults import FaultPlan
    from dvvln.eval.setup import EvalSettings, load_eval_data

    config = json.loads(Path(config_path).read_text())
    settings = EvalSettings(**config["settings"])
    data = load_eval_data(Path(config["root"]), settings)
    plan = FaultPlan(**config["plan"])
    metrics = run_sharded(data, settings, config["out"], backend=config["backend"], model=config["model"],
                          base_url=config.get("base_url"), workers=config["workers"],
                          backend_options=config["backend_options"], wrap_backend=plan,
                          max_retries=config["max_retries"])
    print(json.dumps({"distributed": metrics["distributed"]}), flush=True)


# ---------------------------------------------------------------------- parent


def finished_ids(out: Path) -> set[str]:
    from dvvln.eval.results_file import read_results

    done = set(read_results(out / "results.jsonl"))
    shards = out / "shards"
    if shards.is_dir():
        for path in shards.glob("*.jsonl"):
            try:
                done |= set(read_results(path))
            except (ValueError, OSError):  # being written or removed right now
                pass
    return done


def run_child(config_file: Path, out: Path, kill_after: int | None, delay: float, timeout: float) -> dict:
    """Start the child; SIGKILL its process group once ``kill_after`` new episodes are done."""
    before = len(finished_ids(out))
    log = open(config_file.with_suffix(".log"), "a")
    proc = subprocess.Popen([sys.executable, str(HERE), "child", str(config_file)], stdout=subprocess.PIPE,
                            stderr=log, text=True, start_new_session=True)
    begin = time.perf_counter()
    killed = False
    try:
        while proc.poll() is None:
            if time.perf_counter() - begin > timeout:
                os.killpg(proc.pid, signal.SIGKILL)
                raise TimeoutError(f"child run exceeded {timeout:.0f} s; see {log.name}")
            if kill_after is not None and len(finished_ids(out)) - before >= kill_after:
                time.sleep(delay)
                os.killpg(proc.pid, signal.SIGKILL)
                killed = True
                break
            time.sleep(0.05)
        proc.wait()
    finally:
        log.close()
    stdout = proc.stdout.read() if proc.stdout else ""
    result = {"killed": killed, "rc": proc.returncode, "seconds": round(time.perf_counter() - begin, 1),
              "finished_before": before, "finished_after": len(finished_ids(out))}
    if not killed:
        if proc.returncode != 0:
            raise RuntimeError(f"child run failed with status {proc.returncode}; see {config_file.with_suffix('.log')}")
        result.update(json.loads(stdout.strip().splitlines()[-1]))
    return result


def check(out: Path, reference: Path, episode_ids: list[str]) -> dict:
    lines = [line for line in (out / "results.jsonl").read_text().splitlines() if line.strip()]
    ids = [json.loads(line)["episode_id"] for line in lines]
    metrics = json.loads((out / "metrics.json").read_text())
    expected = json.loads((reference / "metrics.json").read_text())
    mismatched = [k for k in COMPARED if metrics.get(k) != expected.get(k)]
    return {
        "episodes": len(episode_ids),
        "lost": len(set(episode_ids) - set(ids)),
        "duplicated": len(ids) - len(set(ids)),
        "submission_identical": (out / "submission.json").read_bytes() == (reference / "submission.json").read_bytes(),
        "metrics_mismatched": mismatched,
        "SR": (metrics["SR"], expected["SR"]),
        "SPL": (metrics["SPL"], expected["SPL"]),
        "nDTW": (metrics["nDTW"], expected["nDTW"]),
    }


def start_server(model: str, rate: float, seed: int, log_path: Path) -> tuple[subprocess.Popen, str]:
    code = (
        "import json, signal, sys\n"
        "from dvvln.llm.hf import HFBackend\n"
        "from dvvln.llm.server import make_server\n"
        "server = make_server(HFBackend(sys.argv[1], autocast=False, batch_size=1, threads=1), 'soak', "
        "fail_rate=float(sys.argv[2]), fail_seed=int(sys.argv[3]))\n"
        "def stop(*_):\n"
        "    print(json.dumps({'failures': server.failures}), flush=True); sys.exit(0)\n"
        "signal.signal(signal.SIGTERM, stop)\n"
        "print(server.url, flush=True)\n"
        "server.serve_forever()\n"
    )
    log = open(log_path, "a")  # clients killed mid-request leave broken-pipe tracebacks here
    proc = subprocess.Popen([sys.executable, "-c", code, model, str(rate), str(seed)], stdout=subprocess.PIPE,
                            stderr=log, text=True, start_new_session=True)
    log.close()
    url = proc.stdout.readline().strip()
    if not url.startswith("http"):
        proc.kill()
        raise RuntimeError("the loopback server did not start")
    return proc, url


def soak_part(name: str, args, workdir: Path, root: Path, model_path: str, reference: Path,
              episode_ids: list[str], rng: random.Random) -> dict:
    out = workdir / f"run-{name}"
    server = None
    config = {"root": str(root), "out": str(out), "settings": settings_for(args).as_dict(), "workers": args.workers,
              "max_retries": 3, "model": model_path, "backend": "hf", "backend_options": hf_options()}
    digest = args.model == "tiny"
    if name == "hf":
        config["plan"] = {"digest": digest, "rate": args.fault_rate, "seed": args.seed, "attempts": 6,
                          "crash_after_calls": rng.randint(4, 12), "crash_shards": [0], "crash_attempts": [0]}
    else:
        server, url = start_server(model_path, args.fault_rate, args.seed, workdir / "server.log")
        config.update(backend="openai", model="soak", base_url=url, backend_options={"backoff": 0.01})
        config["plan"] = {"digest": digest}
    config_file = workdir / f"{name}.json"
    config_file.write_text(json.dumps(config))
    rounds = []
    try:
        for _ in range(args.kills):
            rounds.append(run_child(config_file, out, kill_after=rng.randint(1, 3), delay=rng.uniform(0.0, 1.0),
                                    timeout=args.timeout))
        rounds.append(run_child(config_file, out, kill_after=None, delay=0.0, timeout=args.timeout))
    finally:
        server_failures = None
        if server is not None:
            server.terminate()
            try:
                stdout, _ = server.communicate(timeout=20)
                server_failures = json.loads(stdout.strip().splitlines()[-1])["failures"]
            except (subprocess.TimeoutExpired, ValueError, IndexError):
                server.kill()
    result = check(out, reference, episode_ids)
    final = rounds[-1]["distributed"]
    faults: dict = {}
    for shard in final["shards"]:
        for key, value in shard["faults"].items():
            if not key.startswith("digest"):
                faults[key] = faults.get(key, 0) + value
    result.update({
        "kills": sum(r["killed"] for r in rounds),
        "kill_points": [r["finished_after"] for r in rounds[:-1]],
        "resumed_at_end": final["resumed_episodes"] + final["recovered_from_shard_files"],
        "worker_failures_final_run": final["worker_failures"],
        "worker_retries_final_run": final["retries"],
        "rerun_episodes_final_run": final["rerun_episodes"],
        "faults_final_run": faults,
        "server_injected_503": server_failures,
        "seconds": round(sum(r["seconds"] for r in rounds), 1),
    })
    return result


def parent(args) -> int:
    from dvvln.eval.backends import make_backend
    from dvvln.eval.experiments import run_one
    from dvvln.eval.faults import FaultPlan
    from dvvln.eval.setup import load_eval_data

    workdir = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="dvvln-soak-"))
    workdir.mkdir(parents=True, exist_ok=True)
    root = build_data(workdir, args.seed)
    if args.model == "tiny":
        from dvvln.llm.tiny import build_tiny_llama

        model_path = str(workdir / "tiny")
        if not (workdir / "tiny" / "config.json").is_file():
            build_tiny_llama(model_path, seed=args.seed)
    else:
        model_path = args.model
    settings = settings_for(args)
    data = load_eval_data(root, settings)
    episode_ids = [e.episode_id for e in data.episodes]
    print(f"soak: {len(episode_ids)} episodes of {root} ({args.split}), model {args.model}, selector "
          f"{args.selector} K={args.K} P={args.P}, {args.workers} workers, {args.kills} driver kills per part, "
          f"fault rate {args.fault_rate}, seed {args.seed}; work dir {workdir}", flush=True)
    reference = workdir / "reference"
    begin = time.perf_counter()
    # one thread, like each worker (torch threads collapse on an oversubscribed CPU)
    backend = FaultPlan(digest=args.model == "tiny")(make_backend("hf", model=model_path, threads=1, **hf_options()))
    run_one(backend, data, settings, reference)
    print(f"undisturbed single-process reference: {time.perf_counter() - begin:.1f} s", flush=True)
    rng = random.Random(args.seed)
    parts = ["hf"]
    if args.server:
        try:
            import dvvln.llm.server  # noqa: F401
            import dvvln.llm.openai_compat  # noqa: F401

            parts.append("server")
        except ImportError:
            print("server part skipped: dvvln.llm.server / openai_compat are not installed")
    results = {}
    for name in parts:
        results[name] = soak_part(name, args, workdir, root, model_path, reference, episode_ids, rng)
        print(f"[{name}] " + json.dumps(results[name]), flush=True)
    ok = all(r["lost"] == 0 and r["duplicated"] == 0 and r["submission_identical"] and not r["metrics_mismatched"]
             for r in results.values())
    print()
    print("| part | episodes | driver kills | lost | duplicated | submission identical | metrics match "
          "| SR (soak / ref) | injected failures | call retries (final run) | worker crashes re-run (final run) | seconds |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name, r in results.items():
        faults = r["faults_final_run"]
        if name == "hf":
            injected = f"{faults.get('injected', 0)} of {faults.get('calls', 0)} calls (final run)"
        else:
            injected = f"{r['server_injected_503']} x 503 (all runs)"
        retries = faults.get("retries", 0) + faults.get("client_retries", 0)
        print(f"| {name} | {r['episodes']} | {r['kills']} | {r['lost']} | {r['duplicated']} | "
              f"{'yes' if r['submission_identical'] else 'NO'} | {'yes' if not r['metrics_mismatched'] else r['metrics_mismatched']} | "
              f"{r['SR'][0]:.1f} / {r['SR'][1]:.1f} | {injected} | {retries} | {r['worker_retries_final_run']} | {r['seconds']} |")
    print("\nsoak " + ("PASSED" if ok else "FAILED"))
    atomic = workdir / "soak.json"
    atomic.with_suffix(".tmp").write_text(json.dumps(results, indent=2))
    os.replace(atomic.with_suffix(".tmp"), atomic)
    return 0 if ok else 1


def main() -> int:
    if len(sys.argv) >= 3 and sys.argv[1] == "child":
        child(sys.argv[2])
        return 0
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--model", default="tiny", help="tiny (random, built here), embedded, or a model directory")
    parser.add_argument("--split", default="val_unseen")
    parser.add_argument("--limit", type=int, default=None, help="only the first N episodes")
    parser.add_argument("--selector", default="dual")
    parser.add_argument("--K", type=int, default=4)
    parser.add_argument("--P", type=int, default=2)
    parser.add_argument("--R", type=int, default=1)
    parser.add_argument("--batch-episodes", type=int, default=None)
    parser.add_argument("--max-new-tokens", type=int, default=12,
                        help="navigation answer length (12 is plenty for the tiny model's digest; 40 for real models)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--kills", type=int, default=3, help="driver SIGKILLs per part")
    parser.add_argument("--fault-rate", type=float, default=0.1)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--timeout", type=float, default=300.0, help="seconds allowed per child run")
    parser.add_argument("--server", action=argparse.BooleanOptionalAction, default=True,
                        help="also soak against a loopback OpenAI-compatible server")
    parser.add_argument("--out", default=None, help="work directory (default: a new temp dir)")
    return parent(parser.parse_args())


if __name__ == "__main__":
    sys.exit(main())
