"""Monte Carlo experiments: the paper's section VI and beyond, on the in-process simulator.

    python -m tools.experiments NAME [--seeds N] [--json] [--workers K] [--scheduler ADDRESS]
    python -m tools.experiments list
    python -m tools.experiments NAME --settings        # what each setting is: its key, variant, overrides
    python -m tools.experiments NAME --markdown        # the tables of docs/results.md, from the JSONL
    python -m tools.experiments random-worlds --worlds 200 --seeds 3

An experiment (tools/experiment_table.py) is worlds x variants of today's defaults. Each
setting is resolved into a complete configuration, the scenario as loaded (after any edit),
the full ControllerConfig, TrackerConfig and SimOptions, and is keyed by a hash of that
(with the record format's version, SCHEMA): a setting whose configuration changed is a new
key and is flown again; results of keys no longer defined stay in the file and are left out.
Each seed of each setting is one flight of `tools.sim.fly`, deterministic for a seed. Seeds
run in parallel: `--workers K` local processes (default: all cores), or `--scheduler ADDRESS`
on a Dask distributed cluster. Every finished flight is appended to `runs/experiments/
NAME.jsonl` (`--out DIR`) at once, with its key, variant, overrides, world and the code's git
commit and the digest of the code that flew and scored it (tools.code_digest); each key's
full configuration goes once to NAME.configs.jsonl. A rerun skips the seeds already there at
the same code, so a sweep survives an interruption (and grows with more seeds), and a result
flown at other code is flown again; `--markdown` says how many of a table's flights the code
of now flew.

With --json: one JSON object per row (tools.experiment_report.summarize): `seeds` (flights),
`collisions_mean` (collision steps per flight, the paper's count) with `collisions_ci95`
(exact Poisson when most flights have none, else a bootstrap over flights), the collision-free
and goal rates (Clopper-Pearson), clearances, times, speeds, the ledger against the count,
and for the random worlds the collisions by cause, the missed goals and the path's cusps.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass, replace
from functools import cached_property
from pathlib import Path
from typing import Any

from smpc_offboard.contracts.scenario import Scenario, load_scenario
from smpc_offboard.contracts.tomlconf import ConfigError, to_data, with_overrides
from smpc_offboard.core.control.config import ControllerConfig
from smpc_offboard.core.tracking.tracker import TrackerConfig
from tools import experiment_report, fleet_report, fleet_sim, scoring, worlds
from tools.code_digest import FLIGHT_CODE, code_digest
from tools.experiment_table import PLANS, FromFile, Generated, Pairs, Plan, Variant
from tools.fleet_sim import FleetOptions
from tools.procs import REPO_ROOT
from tools.sim import FlightRecord, SimOptions, fly

SCHEMA = 1              # the record's format: part of every key
RESULTS = REPO_ROOT / "runs" / "experiments"
TIMING_KEYS = ("sim_speed_x", "step_ms_p50", "step_ms_p99", "wall_s")  # vary run to run: not results
SECTIONS = ("controller", "tracker", "sim", "fleet")


@dataclass(frozen=True)
class Setting:
    """One world x variant, resolved: everything a flight depends on but its seed."""

    label: Pairs               # what the table shows: env or world, variant, the swept values
    variant: str
    overrides: Pairs           # the variant's dotted keys against today's defaults
    world: str                 # where the scenario came from
    scenario: Scenario
    controller: ControllerConfig
    tracker: TrackerConfig
    sim: SimOptions            # its seed is the flight's
    fleet: FleetOptions | None = None   # a fleet's flight (tools.fleet_sim), None: one vehicle's

    def resolved(self) -> dict[str, Any]:
        """The complete configuration as plain data: what the key hashes."""
        sim = to_data(self.sim)
        sim.pop("seed")
        out = {"schema": SCHEMA, "scenario": to_data(self.scenario), "controller": to_data(self.controller),
               "tracker": to_data(self.tracker), "sim": sim}
        return out if self.fleet is None else {**out, "fleet": to_data(self.fleet)}

    @cached_property
    def key(self) -> str:
        text = json.dumps(self.resolved(), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()[:16]


@dataclass(frozen=True)
class Experiment:
    name: str
    about: str
    settings: tuple[Setting, ...]
    seeds: int = 100                       # the default number of seeds
    rows: tuple[str, ...] | None = None    # the label keys a row pools over (None: a row per setting)
    paper: Pairs = ()                      # variant -> the paper's figure
    detail: bool = False
    fleet: bool = False                    # fleet flights (tools.fleet_report's figures)


# --- resolving the table ---------------------------------------------------------------------
def resolve(label: Pairs, world: str, sc: Scenario, variant: Variant, sim: SimOptions,
            fleet: bool = False) -> Setting:
    """A world and a variant as one complete configuration; a bad override names its key."""
    sections = SECTIONS if fleet else SECTIONS[:-1]
    groups: dict[str, dict[str, Any]] = {s: {} for s in sections}
    for k, val in variant.overrides:
        section, _, rest = k.partition(".")
        if section not in groups or not rest:
            raise ConfigError([(k, f"an override is {', '.join(s + '.KEY' for s in sections)}")], variant.name)
        groups[section][rest] = val
    src = f"variant {variant.name!r}"
    return Setting((*label, ("variant", variant.name), *variant.extra), variant.name, variant.overrides, world, sc,
                   with_overrides(ControllerConfig(), groups["controller"], src + " controller"),
                   with_overrides(TrackerConfig(), groups["tracker"], src + " tracker"),
                   with_overrides(sim, groups["sim"], src + " sim"),
                   with_overrides(FleetOptions(), groups["fleet"], src + " fleet") if fleet else None)


def _worlds(plan: Plan, count: int | None) -> Iterator[tuple[Pairs, str, Scenario, SimOptions]]:
    several = len(plan.worlds) > 1
    for w in plan.worlds:
        if isinstance(w, FromFile):
            sc = load_scenario(REPO_ROOT / w.path)
            if w.edit:
                sc = worlds.EDITS[w.edit](sc)
            where = w.path + (f" + {w.edit}" if w.edit else "")
            yield ((("env", w.label),) if several else ()), where, sc, SimOptions()
        else:
            assert isinstance(w, Generated)
            knobs = worlds.make_knobs(dict(w.knobs))
            for seed in range(w.first_seed, w.first_seed + (count if count is not None else w.count)):
                sc = worlds.generate_world(seed, knobs).scenario
                yield (("world", seed),), f"tools.worlds seed {seed}", sc, SimOptions(seconds=worlds.time_limit_s(sc))


def build(name: str, plan: Plan, count: int | None = None) -> Experiment:
    """The plan's settings; two that resolve to the same configuration are one, named by both."""
    out: dict[str, Setting] = {}
    for label, where, sc, sim in _worlds(plan, count):
        for var in plan.variants:
            s = resolve(label, where, sc, var, sim, plan.fleet)
            if s.key in out:
                first = out[s.key]
                both = f"{first.variant} = {s.variant}"
                s = replace(first, variant=both,
                            label=tuple((k, both if k == "variant" else val) for k, val in first.label))
            out[s.key] = s
    return Experiment(name, plan.about, tuple(out.values()), plan.seeds, plan.rows, plan.paper, plan.detail,
                      plan.fleet)


def experiment(name: str, worlds_count: int | None = None) -> Experiment:
    if name not in PLANS:
        raise KeyError(f"unknown experiment {name!r}; one of: {', '.join(PLANS)}")
    return build(name, PLANS[name], worlds_count)


def experiments() -> dict[str, Experiment]:
    return {name: build(name, plan) for name, plan in PLANS.items()}


# --- one flight ------------------------------------------------------------------------------
def fly_setting(setting: Setting, seed: int) -> FlightRecord:
    return fly(setting.scenario, setting.controller, replace(setting.sim, seed=seed), setting.tracker)


def fleet_figures(setting: Setting, seed: int) -> dict[str, Any]:
    """One seeded flight of a fleet setting (tools.fleet_sim): its summary, each vehicle's
    goal, time, collisions and clearance."""
    assert setting.fleet is not None
    fl = fleet_sim.fly(setting.scenario, setting.controller, replace(setting.sim, seed=seed), setting.fleet,
                       setting.tracker)
    s = fl.summary()
    keep = ("vehicle", "cooperating", "goal_reached", "goal_time_s", "collisions", "min_clearance_m", "risk_spent")
    s["per_vehicle"] = [{k: v[k] for k in keep} for v in s["per_vehicle"]]
    return s


def run_one(setting: Setting, seed: int) -> dict[str, Any]:
    """One seeded flight of a setting: what produced it, its summary (tools.sim or, for a
    fleet, tools.fleet_sim) and figures."""
    head = {"key": setting.key, "variant": setting.variant, "overrides": dict(setting.overrides),
            "world": setting.world, "label": dict(setting.label), "seed": seed}
    if setting.fleet is not None:
        return {**head, **fleet_figures(setting, seed)}
    fl = fly_setting(setting, seed)
    s = {k: (v.item() if hasattr(v, "item") else v) for k, v in fl.summary().items()}
    figures = scoring.flight_figures(fl, setting.scenario, setting.controller.obstacles.r_safe_m, s)
    return {**head, "wall_s": round(fl.wall_s, 3), **s, **figures}


# --- running a sweep ---------------------------------------------------------------------------
def git_commit() -> str | None:
    """The code's commit (+dirty with uncommitted changes to the flight code's tracked files:
    not the results a sweep appends to), None without git."""
    try:
        head = subprocess.run(["git", "-C", str(REPO_ROOT), "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(REPO_ROOT), "status", "--porcelain", "--untracked-files=no", "--",
                                *FLIGHT_CODE], capture_output=True, text=True, check=True, timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return head + ("+dirty" if dirty else "")


def read_jsonl(path: Path) -> Iterator[dict[str, Any]]:
    """The records of a JSONL file; a torn (interrupted) line is skipped."""
    if not path.exists():
        return
    for line in path.read_text().splitlines():
        try:
            r = json.loads(line)
        except ValueError:
            continue
        if isinstance(r, dict) and "key" in r:
            yield r


def done_seeds(path: Path, code: str | None = None) -> dict[str, dict[int, dict[str, Any]]]:
    """What a JSONL file already holds: key -> seed -> result (flown at `code` only, given one;
    of several, the last)."""
    out: dict[str, dict[int, dict[str, Any]]] = {}
    for r in read_jsonl(path):
        if "seed" in r and (code is None or r.get("code") == code):
            out.setdefault(r["key"], {})[int(r["seed"])] = r
    return out


def configs_path(out: Path) -> Path:
    return out.with_name(out.stem + ".configs.jsonl")


def _append(path: Path, records: Iterator[dict[str, Any]]) -> Iterator[dict[str, Any]]:
    """Append each record as it comes (after a torn last line, on a line of its own)."""
    torn = path.exists() and path.stat().st_size > 0 and not path.read_bytes().endswith(b"\n")
    with path.open("a") as fh:
        if torn:  # an interrupted write: its line stays unreadable, the next one starts afresh
            fh.write("\n")
        for rec in records:
            fh.write(json.dumps(rec) + "\n")
            fh.flush()
            yield rec


def _local(tasks: list[tuple[Setting, int]], workers: int) -> Iterator[dict[str, Any]]:
    if workers <= 1:
        for s, seed in tasks:
            yield run_one(s, seed)
        return
    from concurrent.futures import ProcessPoolExecutor, as_completed

    with ProcessPoolExecutor(max_workers=workers) as ex:
        futs = [ex.submit(run_one, s, seed) for s, seed in tasks]
        for f in as_completed(futs):
            yield f.result()


def _dask(tasks: list[tuple[Setting, int]], address: Any) -> Iterator[dict[str, Any]]:
    from dask.distributed import Client, as_completed

    client = address if hasattr(address, "submit") else Client(address)
    try:
        futs = [client.submit(run_one, s, seed, pure=False) for s, seed in tasks]
        for f in as_completed(futs):
            yield f.result()
    finally:
        if client is not address:
            client.close()


def run(exp: Experiment, seeds: int, out: Path, workers: int | None = None, scheduler: Any = None,
        progress: bool = True, first_seed: int = 1) -> list[dict[str, Any]]:
    """Fly what is missing of `seeds` seeds per setting, appending each result as it comes;
    return every result of these seeds (old and new)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    code = code_digest()
    have = done_seeds(out, code)   # a result flown at other code is flown again
    wanted = range(first_seed, first_seed + seeds)
    tasks = [(s, seed) for seed in wanted for s in exp.settings if seed not in have.get(s.key, {})]
    known = {r["key"] for r in read_jsonl(configs_path(out))}
    fresh = {s.key: s for s, _ in tasks if s.key not in known}
    for _ in _append(configs_path(out), ({"key": k, "variant": s.variant, "world": s.world, **s.resolved()}
                                         for k, s in fresh.items())):
        pass
    bar: Any = None
    if progress and tasks:
        from tqdm import tqdm

        bar = tqdm(total=len(tasks), desc=exp.name, unit="flight", file=sys.stderr, smoothing=0.1)
    commit = git_commit()
    stream = _dask(tasks, scheduler) if scheduler is not None else _local(tasks, workers or os.cpu_count() or 1)
    for rec in _append(out, ({"experiment": exp.name, "commit": commit, "code": code, **r} for r in stream)):
        have.setdefault(rec["key"], {})[int(rec["seed"])] = json.loads(json.dumps(rec))  # as it reads back
        if bar is not None:
            bar.update(1)
    if bar is not None:
        bar.close()
    return [have[s.key][seed] for s in exp.settings for seed in wanted if seed in have.get(s.key, {})]


def recorded_worlds(out: Path) -> int | None:
    """The highest generated world's seed a JSONL file holds (None: no generated world)."""
    seeds = [int(r["label"]["world"]) for r in read_jsonl(out) if isinstance(r.get("label", {}).get("world"), int)]
    return max(seeds) if seeds else None


@dataclass(frozen=True)
class Recorded:
    results: list[dict[str, Any]]   # per setting and seed, the one flown at the code of now, else the last
    undefined: int                  # results of settings no longer defined (left out)
    at_code: int                    # of `results`, those flown at the code of now
    code: str                       # the code of now (tools.code_digest)

    def freshness(self) -> str:
        """One line for the tables: how many of their flights the code of now flew."""
        n = len(self.results)
        if self.at_code == n:
            return f"All {n} flights flown at the code of now (tools.code_digest {self.code})."
        old = sorted({(r.get("commit") or "?")[:7] for r in self.results if r.get("code") != self.code})
        return (f"**{n - self.at_code} of {n} flights were flown at older code** (commits {', '.join(old)}; "
                f"tools.code_digest now {self.code}): `tools.experiments` flies them again.")


def recorded(exp: Experiment, out: Path) -> Recorded:
    """The results the file holds for the experiment's settings, preferring those flown at the
    code of now."""
    code = code_digest()
    have, now = done_seeds(out), done_seeds(out, code)
    keys = {s.key for s in exp.settings}
    undefined = sum(len(v) for k, v in have.items() if k not in keys)
    results = [now.get(s.key, {}).get(seed, r) for s in exp.settings for seed, r in have.get(s.key, {}).items()]
    return Recorded(results, undefined, sum(r.get("code") == code for r in results), code)


# --- the command line ----------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m tools.experiments", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("name", help="an experiment (`list` names them)")
    ap.add_argument("--seeds", type=int, help="seeds per setting (default: the experiment's)")
    ap.add_argument("--first-seed", type=int, default=1)
    ap.add_argument("--worlds", type=int, help="generated worlds (random-worlds; default: the experiment's, and "
                    "with --markdown or --plot as many as the JSONL holds)")
    ap.add_argument("--workers", type=int, help="local worker processes (default: all cores)")
    ap.add_argument("--scheduler", help="a Dask distributed scheduler address, e.g. tcp://10.0.0.5:8786")
    ap.add_argument("--out", type=Path, default=RESULTS, help="folder of the JSONL files")
    ap.add_argument("--json", action="store_true", help="one JSON object per row")
    ap.add_argument("--markdown", action="store_true", help="the results tables (from what the JSONL holds)")
    ap.add_argument("--plot", type=Path, metavar="PNG", help="the experiment's chart (from what the JSONL holds)")
    ap.add_argument("--settings", action="store_true", help="each setting's key, world, variant and overrides")
    ap.add_argument("--where", action="append", default=[], metavar="KEY=VALUE",
                    help="only the settings whose label has KEY=VALUE (repeatable), e.g. --where variant=default")
    ap.add_argument("--no-progress", action="store_true")
    return ap


def select(exp: Experiment, where: list[str]) -> Experiment:
    """The experiment with only the settings whose labels match every KEY=VALUE (a merged
    variant "a = b" matches a and b)."""
    want = []
    for w in where:
        k, sep, val = w.partition("=")
        if not sep:
            raise SystemExit(f"tools.experiments: --where wants KEY=VALUE, got {w!r}")
        want.append((k, val))

    def match(s: Setting, k: str, val: str) -> bool:
        got = str(dict(s.label).get(k))
        return got == val or val in got.split(" = ")

    keep = tuple(s for s in exp.settings if all(match(s, k, val) for k, val in want))
    if not keep:
        raise SystemExit(f"tools.experiments: no setting of {exp.name} matches {' '.join(where)}")
    return replace(exp, settings=keep)


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    if a.name == "list":
        for name in PLANS:
            e = experiment(name)
            print(f"{name:22s} {len(e.settings)} settings x {e.seeds} seeds: {e.about}")
        return 0
    path = a.out / f"{a.name}.jsonl"
    count = a.worlds if a.worlds or not (a.markdown or a.plot) else recorded_worlds(path)
    try:
        exp = experiment(a.name, count)
    except (KeyError, ConfigError) as e:
        print(f"tools.experiments: {e}", file=sys.stderr)
        return 2
    exp = select(exp, a.where) if a.where else exp
    if a.settings:
        for s in exp.settings:
            print(json.dumps({"key": s.key, "world": s.world, "variant": s.variant, "overrides": dict(s.overrides)}))
        return 0
    if a.markdown or a.plot:
        rec = recorded(exp, path)
        results = rec.results
        if rec.undefined:
            print(f"tools.experiments: {path}: {rec.undefined} results of settings no longer defined left out",
                  file=sys.stderr)
    else:
        results = run(exp, a.seeds or exp.seeds, path, a.workers, a.scheduler, progress=not a.no_progress,
                      first_seed=a.first_seed)
    report: Any = fleet_report if exp.fleet else experiment_report
    rows = report.summarize(exp, results)
    if a.plot:
        report.plot(exp, rows, a.plot)
    if a.markdown:
        print(report.markdown(exp, rows) + ("\n\n" + rec.freshness() if rec.results else ""))
    elif a.plot:
        print(a.plot)
    elif a.json:
        for r in rows:
            print(json.dumps(r), flush=True)
    else:
        for r in rows:
            print(report.line(exp, r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
