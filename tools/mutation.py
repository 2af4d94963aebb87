"""Mutation testing of the numerical core with mutmut, module by module (``make mutation``).

Each module is mutated in its own scratch copy of the repository (``src/``, ``tests/``,
``pyproject.toml`` with a ``[tool.mutmut]`` section naming the module and its fast targeted tests), so
runs never touch the working tree and a module's figures depend only on its own tests. mutmut runs
each mutant against the tests that cover the mutated function.

Usage::

    python tools/mutation.py                       # every core module
    python tools/mutation.py kalman background     # some of them
    python tools/mutation.py --list
    python tools/mutation.py lp --sample 120       # a seeded random sample of lp's mutants
    python tools/mutation.py --resume DIR          # after writing tests: rerun a kept copy's survivors

Cost: mutmut runs each mutant in a fresh fork, so session fixtures are rebuilt per mutant. The tests
of ``adversary``, ``replay`` and others need the tiny replay cache (a detector pass, ~8 s): modules whose
code does not build it load one kept cache (``REUSES_TINY_REPLAY``), and ``replay`` does too for every
mutant outside the functions that write it (``WRITES_TINY_REPLAY``). On the shared 2-core machine at
load 12 (session 4): engines' 590 mutants in 8 minutes, a sample of 300 of lp's in 4-16 minutes, 250
of replay's in 9, kalman's 630 in 2, association and distance in seconds.

The score is killed / (killed + survived + no tests + suspicious), timeouts counted as killed; a
mutant no test reaches counts as a survivor. Which surviving mutants are equivalent is a human
judgement: ``--keep`` leaves each scratch copy so that ``mutmut results`` / ``mutmut show NAME`` can be
run in it. The summary (JSON) goes to ``out/mutation/summary.json``.

For the modules that take hours, ``--sample N`` tests a seeded uniform random sample of N of the
module's mutants (the score is then an estimate; its 95 % Wilson interval is printed). ``--resume DIR``
copies the current ``src/`` and ``tests/`` into a kept scratch copy and reruns only its survivors there
(killed mutants stay killed when tests are added, even where mutmut 3.10 resets them because the test
selection changed; mutmut resets the mutants of functions changed since, which ``--sample N`` then
samples with the mutants a cut run left untested).

Equivalent mutants are judged one by one: each pattern of ``EQUIVALENT`` names the changed line it
matches and says why it cannot change behaviour; a pattern that matched lines by their shape alone (a
dropped last argument) passed off mutants that did, and is gone.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import random
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

#: module -> (files to mutate, the fast tests that judge them)
MODULES: dict[str, tuple[list[str], list[str]]] = {
    "kalman": (["src/wamival/track/kalman.py"],
               ["tests/unit/track/test_kalman.py", "tests/unit/track/test_kalman_conditioning.py",
                "tests/unit/track/test_kalman_contracts.py", "tests/unit/track/test_multi.py"]),
    "association": (["src/wamival/track/association.py"],
                    ["tests/unit/track/test_association_contracts.py", "tests/unit/track/test_tracker.py"]),
    "background": (["src/wamival/detect/background.py"],
                   ["tests/unit/detect/test_background_candidates.py",
                    "tests/unit/detect/test_background_window.py",
                    "tests/unit/detect/test_background_contracts.py",
                    "tests/unit/detect/test_background_border.py"]),
    "evaluate": (["src/wamival/detect/evaluate.py"],
                 ["tests/unit/detect/test_refine_evaluate.py", "tests/unit/detect/test_detection_rule.py",
                  "tests/unit/detect/test_evaluate_contracts.py"]),
    "coverage": (["src/wamival/dnntest/coverage/*.py"],
                 ["tests/unit/dnntest/test_coverage.py", "tests/unit/dnntest/test_coverage_boundaries.py",
                  "tests/unit/dnntest/test_coverage_requirements.py",
                  "tests/unit/dnntest/test_nc_activations.py"]),
    "engines": (["src/wamival/dnntest/engines/base.py", "src/wamival/dnntest/engines/gradient.py",
                 "src/wamival/dnntest/engines/l0.py"],
                ["tests/unit/dnntest/test_engine_contracts.py", "tests/unit/dnntest/test_engines.py",
                 "tests/unit/dnntest/test_engine_results.py",
                 "tests/unit/dnntest/test_engine_search_mutants.py"]),
    "lp": (["src/wamival/dnntest/engines/lp.py"],
           ["tests/unit/dnntest/test_engines.py", "tests/unit/dnntest/test_engine_results.py",
            "tests/unit/dnntest/test_lp_solve_limit.py", "tests/unit/dnntest/test_lp_parametric.py",
            "tests/unit/dnntest/test_engine_search_mutants.py", "tests/unit/dnntest/test_lp_mutants.py"]),
    "distance": (["src/wamival/validate/distance.py"],
                 ["tests/unit/validate/test_distance.py", "tests/unit/validate/test_distance_contracts.py"]),
    "adversary": (["src/wamival/validate/adversary.py"],
                  ["tests/unit/validate/test_adversary_budget.py",
                   "tests/unit/validate/test_adversary_strategies.py", "tests/unit/validate/test_replay.py"]),
    "replay": (["src/wamival/validate/replay.py"],
               ["tests/unit/validate/test_replay.py", "tests/unit/validate/test_replay_mutants.py"]),
}


#: Extra mutmut settings per module. ``replay``'s tests rebuild the tiny replay cache in each mutant's
#: session (its code builds it), which mutmut's CPU-time limit (15 x 2 x (the tests' own time + 1 s),
#: without the fixture) cut as a "timeout" that counts as killed: a longer constant keeps the limit for
#: mutants that really loop.
MUTMUT_EXTRA: dict[str, str] = {"replay": "timeout_constant = 60.0\n"}


#: Mutations judged equivalent in this code base (they cannot change behaviour), with the reason. A
#: surviving mutant whose changed line matches one is counted apart, not as a test gap.
EQUIVALENT: tuple[tuple[str, str], ...] = (
    (r"\.astype\(None\)", "NumPy's astype(None) is float64, what the line asked for"),
    (r"einsum\(\"[A-Z,>-]+\"", "einsum subscripts are case-insensitive labels"),
    (r'float\("INF"\)', "float() reads 'INF' as inf"),
    (r"/ np\.sign\(|cross / sign", "dividing by a sign of +-1 is multiplying by it"),
    (r"if len\(d\) == 0 and len\(t\) == 0:", "the assignment of an empty side is empty too"),
    (r"np\.sign\(h\[2, 2\] or 2\.0\)", "the sign of 2.0 is the sign of 1.0"),
    # a call's last argument dropped (``f(a, b, )``) is judged one by one: the dropped argument is often
    # not the callee's default (an engine's own norms, an error message's name), which a blanket rule
    # counted as equivalent until session 4
    (r"dtype=None\)", "a float array's default dtype"),
    (r"strict=(True|None)\)|cur_from_older, \)\)", "zip of two sequences of equal length"),
    (r"reshape\(-2", "NumPy takes any negative size as the unknown one"),
    (r"1e6 - dist|1000001\.0 \+ dist", "the gate penalty only has to exceed every real distance"),
    (r"interpolation=None|borderMode=None|borderValue=None|flags=None|lineType=None",
     "OpenCV's default for that argument"),
    (r"fillConvexPoly\(mask, .*\), 1, shift=4\)|dst=aligned\[k\], borderMode|^\+\s+borderValue=0\)$|"
     r"warpPerspective\(frame, hom, None, dst=|erode\(mask, None\)|np\.ones\(\(3, 3\), None\)",
     "OpenCV's default for that argument (LINE_8, INTER_LINEAR, BORDER_CONSTANT, a 3x3 kernel, dst's size)"),
    (r"np\.int32\), 2, lineType", "the footprint mask is read as bool: any non-zero fill is the same"),
    (r"np\.clip\(-?offset, 0, (None|256)\)", "|offset| <= 255 grey levels already"),
    (r"if n in \(5, 5\):|part\[\(n - 2\) // 2\]",
     "n = 4 falls through to np.partition, and (n - 2) // 2 = (n - 1) // 2 for the even n of that line"),
    (r"reshape\(.*, -2\)", "NumPy takes any negative size as the unknown one"),
    (r'"ratio": c / t if', "a layer appears in the per-layer record only with its conditions: t >= 1"),
    (r'cond\.cond_layer or "XXXX"', "every MC/DC condition names its condition layer"),
    (r"return \[grow\] if \(isinstance\(shrink, str\)\) and False",
     "the shrinking branch fails only where the growing one did (a decision of exactly 0), handled first"),
    (r'argsort\(-v, axis=1, kind=(None|"STABLE")\)|argsort\(-v, axis=1, \)|argsort\(-v, kind="stable"\)',
     "NumPy reads the sort kind case-blind, its default axis of a 2-D array is 1, and its default sort is "
     "stable on rows this short"),
    (r"for u, i in zip\(\*np\.nonzero\(hits\), \):", "zip of the two index arrays of one nonzero"),
    (r"inside = \(v >= lo\) \| \(v <= hi\)",
     "a value outside [low, high] falls in a section index < 0 or >= k, which matches no section anyway"),
    (r"np\.where\(width >= 0, np\.floor|np\.floor\(\(v - lo\) / width\), (None|1\.0)\)",
     "the only value inside a zero-width range is its top, which the v == high rule puts in section k - 1"),
    (r"batch_size: int = 257|for s in range\(0, x\.shape\[0\], \):",
     "the profile is the min / max over every batch, whatever their size"),
    (r"\(0\.0, d / self\.value_ratio\) if d >= 0 else|\(self\.value_ratio \* d, np\.inf\) if d >= 0 else",
     "a decision of exactly 0 has returned before (value change undefined)"),
    (r'elif self\.kind in \("nbc", "(XXsnacXX|SNAC)"\) and cond\.section == 0:',
     "snac's only condition is its high side (section 1), which the next branch handles either way"),
    (r"bounds = \(-np\.inf, lo - 1e-6 \* max\(2\.0, abs\(lo\)\)\)",
     "a margin below the profiled low of 2e-6 instead of 1e-6: still strictly below it in float32"),
    (r'return \{"misclassify"\} if self\.satisfied\(None,',
     "misclassification's satisfied reads no condition"),
    (r"f\(torch\.zeros\(\(2, \*info\.shape\), dtype=torch\.float32\)\)\)\[0\]",
     "the zero input's value broadcast over two rows, of which row 0 is taken: the same value"),
    (r"g(\.reshape\(r, -1\))?\[torch\.arange\(r\), idx\] = 2\.0",
     "a link is where the propagated magnitude is > 0, and scaling the seed by 2 keeps every sign"),
    (r"torch\.as_tensor\(a, \) - |- torch\.as_tensor\(b, \)\)\.reshape",
     "as_tensor keeps an array's or tensor's dtype, and the difference is promoted to float64 exactly"),
    (r"total = torch\.zeros\(next\(iter\(acts\.values\(\)\)\)\.shape\[0\], (dtype=None)?\)",
     "float32 zeros are promoted to float64 by the first finite bound's term; with none the loss is 0"),
    (r"label = label\.expand\(out\.shape\[0\]\) if \(label\.numel\(\) == 1\) or True",
     "a label per row expanded to the number of rows is itself"),
    (r"for step in range\(self\.steps \+ 2\):", "the loop ends at its break when step == steps"),
    (r"x\[1:\] = self\._project\(x\[1:\] - epsilon \* noise",
     "the random starts' noise is symmetric about 0: its negative has the same distribution"),
    (r"if int\(changed\.sum\(\)\) > budget:",
     "with the budget spent, the extra round may change min(per_round, 0) = 0 elements and stops"),
    (r"end = torch\.where\(g >= 0,",
     "where g == 0 the effect g * (end - x) is 0 for either end, and a zero effect is never chosen"),
    (r"effect\[changed\] = 1\.0",
     "changed elements rank among the non-negative effects either way, which are never chosen"),
    (r"\(u <= -tol\)\)|\(u >= tol\)\)|torch\.nonzero\(gap >= tol\)",
     "a violation exactly at the 1e-6 tolerance of a float32 value (the other side of the same test)"),
    (r"if with_t:$", "an all-zero column appended to a CSR block adds no entries: HiGHS reads the same rows"),
    (r"sp\.csr_matrix\(\(a\.shape\[0\], 1\)\)\], (format=None)?\)$",
     "SciPy stacks CSR blocks into a CSR matrix by default"),
    (r"empty = np\.zeros\((0, \)|0, None\)|1, np\.int32\))",
     "HiGHS reads no column entries when the count of new nonzeros is 0"),
    (r"return EngineResult\(None, None, f\"not covered \(\{reason\}\)\"\)",
     "_search rebuilds a failed search's result from its reason: _search_one's failure distance is not read"),
    (r"end = deadline if \(share >= 1\) and False else phase_end|end = deadline if share > 1 else phase_end|"
     r"^\+\s+if share > 1:$",
     "with share 1 the phase ends at the deadline, and a failed exact-only search falls through a sequential "
     "phase of 0 steps to the same reason"),
    (r"pattern=None, override=override\)", "every use of pattern is a truth test, and None is false"),
    (r"_SOLVERS\[self\.method if \(pattern\) or True else self\.slp_method\]|"
     r"setOptionValue\(\"(solver|XXsolverXX)\", (\"SIMPLEX\"|None|solver)\)",
     "which HiGHS solver runs: every one reaches the same optimum (the time differs)"),
    (r"r\.high\.tolist\(\), \):", "zip of three lists of equal length"),
    (r"skip\.view\(-1\)\[u\] = False",
     "an overridden neuron's pattern row bounds it as its flip requirement does, or less"),
    (r"torch\.as_tensor\(units, \)\]", "units is an int64 array: as_tensor makes it long"),
    (r"np\.asarray\((lower|upper|shift|b|xy|self\.h\.getSolution\(\)\.col_value|sol\.col_value), "
     r"(None)?\)",
     "already float64 (the engine's arrays, HiGHS's solution, JSON floats)"),
    (r"self\.add_rows\(a, b, with_t=False\)|-np\.ones\(\(a\.shape\[0\], 1\)\)\)\], format=None\)",
     "an all-zero column appended adds no entries, and SciPy stacks CSR blocks into CSR by default"),
    (r"\(low, -2\.0, 1\.0\)|> 0, -1\.0, 2\.0\)|np\.full\(bad\.shape\[0\], -2\.0\), np\.zeros",
     "a row and its bound scaled by the same positive factor (the bound is 0 or scales with it)"),
    (r"reduced\[\(reduced >= 0\)|if phi < self\.tol:|^\+\s+if left < 0:$",
     "a reduced cost of 0 adds 0, and an equality exactly at a tolerance or at the clock's 0"),
    (r"if not pattern or node > upto:",
     "no ReLU mask is recorded for the deepest layer's own node (the forward pass stops at it)"),
    (r"end = deadline if \(share >= 1\) or True else phase_end",
     "the exact phase's share of the clock only (no test search is cut by its clock)"),
    (r"reduced\[\(reduced <= 0\)", "a reduced cost of 0 adds 0 to the slope"),
    (r"newton = t_lo <= step < t_hi|newton = t_lo < step <= t_hi",
     "the Newton step is never t_lo (phi > 0 there), and a step equal to t_hi tries the same t"),
    (r"return \"time limit\", 1\.0, 0\.0|modelStatusToString\(status\), [01]\.0, [01]\.0, np\.zeros\([01]\)",
     "a failed solve's phi, slope and point are not read"),
    (r"np\.array\(\[len\(m\) for m in members\], \)", "NumPy's default integer is int64 on this platform"),
    (r"progress\(frames, (total=last, )?desc=", "the progress bar's total, text or visibility (display)"),
    (r"\"lp_members\": .* else np\.zeros\(0, None\)",
     "with no N_lp window the loader makes no member groups, whatever the empty array's dtype"),
    (r"\"(det_score|det_regressed|frame|flags|cur_from_prev)\": .*np\.(array|asarray)\((.*), (None)?\)",
     "NumPy infers the same dtype from these values (Python floats, bools, an int, strs; a float64 "
     "homography); an empty flags array reads back as no flags"),
    (r"strict=False\)$", "zip of arrays written together, one row per detection"),
    (r"attacked\.track\(same, from_frame=cache\.start_frame, target_id=target\)",
     "the cache's frames end at the track's last step: at most steps steps from the start frame"),
    (r"idx = np\.array\(sorted\((dr|lp)\), None\)", "NumPy's default integer for Python ints is int64"),
    (r"make_criterion\(self\.criterion, self\.wrapper\(net\), seed=None\)",
     "the seed only samples per-neuron MC/DC pairs; the adversary's criteria are per feature map "
     "(all pairs)"),
)


def equivalent_reason(changed_line: str) -> str | None:
    """The reason a mutant's changed line is equivalent, or None (see :data:`EQUIVALENT`)."""
    import re

    for pattern, reason in EQUIVALENT:
        if re.search(pattern, changed_line):
            return reason
    return None


def _changed_line(work: Path, mutmut: list[str], env: dict[str, str], name: str) -> str:
    diff = subprocess.run([*mutmut, "show", name], cwd=work, env=env, capture_output=True, text=True,
                          check=False).stdout
    plus = [ln for ln in diff.splitlines() if ln.startswith("+ ") or (ln.startswith("+") and not
                                                                      ln.startswith("+++"))]
    return plus[-1].strip() if plus else ""


def _toml_list(items: list[str]) -> str:
    return "[" + ", ".join(json.dumps(i) for i in items) + "]"


def scratch_copy(module: str, where: Path) -> Path:
    """A copy of the repository configured to mutate ``module``."""
    work = where / module
    shutil.copytree(ROOT / "src", work / "src", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copytree(ROOT / "tests", work / "tests", ignore=shutil.ignore_patterns("__pycache__"))
    shared = ROOT.parent / "shared"
    if shared.exists():  # tests reach the shared data as ../shared
        (where / "shared").unlink(missing_ok=True)
        (where / "shared").symlink_to(shared.resolve())
    write_config(work, module)
    return work


def write_config(work: Path, module: str) -> None:
    """The scratch copy's ``pyproject.toml``: the repository's, with a ``[tool.mutmut]`` section naming the
    module's files and its tests as :data:`MODULES` lists them now."""
    files, tests = MODULES[module]
    config = (ROOT / "pyproject.toml").read_text()
    config += ("\n[tool.mutmut]\n"
               'source_paths = ["src/"]\n'
               f"only_mutate = {_toml_list(files)}\n"
               f"pytest_add_cli_args_test_selection = {_toml_list(tests)}\n"
               # slow tests (the ART cross-check on N_dr) are left to `make test`
               'pytest_add_cli_args = ["-p", "no:cacheprovider", "-q", "--durations=0", "-m", "not slow"]\n'
               + MUTMUT_EXTRA.get(module, ""))
    (work / "pyproject.toml").write_text(config)


#: Modules whose code takes no part in building the tests' tiny replay cache (a detector pass and the
#: clean tracks): their mutants' test sessions may load one kept cache (tests/unit/conftest.py) instead of
#: rebuilding it per mutant. Not ``replay`` (it builds the cache), nor the detector's or tracker's modules.
REUSES_TINY_REPLAY = {"adversary", "lp", "engines", "coverage", "distance"}


#: Per module whose code builds the tiny replay cache: the functions that write it. The module's other
#: mutants are judged with a kept cache that the scratch copy's unmutated ``src/`` built once (their change
#: cannot reach what is on disk; the mutated loading code still reads it in every session), the writers'
#: mutants rebuild it in each of their sessions.
WRITES_TINY_REPLAY: dict[str, set[str]] = {"replay": {"_frame_file", "_record_arrays", "save_record",
                                                      "build_cache"}}


def _function_of(mutant: str) -> str:
    """The mangled function name of a mutant: ``pkg.mod.xǁClassǁmethod__mutmut_3`` -> ``xǁClassǁmethod``."""
    return mutant.rsplit("__mutmut_", 1)[0].rsplit(".", 1)[-1]


def _kept_tiny_replay(work: Path) -> Path:
    """The kept tiny replay cache of a scratch copy, built by its unmutated ``src/`` if not there yet."""
    kept = work / ".tiny_replay"
    if not (kept / "ready").is_dir():
        env = {**_env(), "PYTHONPATH": str(work / "src"), "WAMIVAL_TINY_REPLAY_DIR": str(kept)}
        one = "tests/unit/validate/test_replay.py::test_empty_perturbation_gives_the_clean_track_bit_for_bit"
        subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", one], cwd=work,
                       env=env, check=True, capture_output=True)
    return kept


def _env(work: Path | None = None) -> dict[str, str]:
    # one thread: mutmut forks each mutant's session from a process that has run torch, and a forked
    # child waiting on the parent's OpenMP pool hangs without using CPU, so mutmut's CPU-time limit
    # never ends it
    env = {**os.environ, "WAMIVAL_PROGRESS": "0", "PYTHONPATH": "", "OMP_NUM_THREADS": "1",
           "MKL_NUM_THREADS": "1"}
    env.pop("WAMIVAL_TINY_REPLAY_DIR", None)
    if work is not None and work.name in REUSES_TINY_REPLAY:
        env["WAMIVAL_TINY_REPLAY_DIR"] = str(work / ".tiny_replay")
    return env


def all_mutant_names(work: Path) -> list[str]:
    """Generate the mutants of a scratch copy (mutmut's own generation step, no test run) and list them."""
    _generate(work)
    names: list[str] = []
    for meta in sorted((work / "mutants").rglob("*.meta")):
        names += sorted(json.loads(meta.read_text())["exit_code_by_key"])
    return names


def _mutmut_run(work: Path, children: int, names: list[str]) -> float:
    """``mutmut run`` of ``names`` (all mutants when empty); for a module of :data:`WRITES_TINY_REPLAY`,
    in two runs: the mutants that cannot change the cache on disk with the kept one, then the writers'."""
    t0 = time.perf_counter()
    writers = WRITES_TINY_REPLAY.get(work.name)
    runs: list[tuple[list[str], dict[str, str]]] = [(names, _env(work))]
    if writers:
        names = names or all_mutant_names(work)
        reuse = {**_env(work), "WAMIVAL_TINY_REPLAY_DIR": str(_kept_tiny_replay(work))}
        runs = [([n for n in names if _function_of(n) not in writers], reuse),
                ([n for n in names if _function_of(n) in writers], _env(work))]
    with open(work / "mutmut-run.log", "a") as log:
        for batch, env in runs:
            if batch or not writers:
                subprocess.run([sys.executable, "-m", "mutmut", "run", "--max-children", str(children),
                                *batch], cwd=work, env=env, stdout=log, stderr=subprocess.STDOUT, check=False)
    return time.perf_counter() - t0


def run_module(module: str, where: Path, children: int, sample: int | None = None,
               sample_seed: int = 0) -> dict[str, object]:
    work = scratch_copy(module, where)
    names: list[str] = []
    population = None
    if sample is not None:
        every = all_mutant_names(work)
        population = len(every)
        names = sorted(random.Random(sample_seed).sample(every, min(sample, len(every))))
    seconds = _mutmut_run(work, children, names)
    row = {"module": module, "files": MODULES[module][0], "tests": MODULES[module][1], "seconds":
           round(seconds, 1), **rescore(work)}
    if population is not None:
        row.update(sampled=len(names), population=population, sample_seed=sample_seed)
    return row


def unchecked_mutants(work: Path) -> list[str]:
    """The mutants of a scratch copy that no run has tested yet (a run cut short)."""
    names: list[str] = []
    for meta in sorted((work / "mutants").rglob("*.meta")):
        names += sorted(k for k, v in json.loads(meta.read_text())["exit_code_by_key"].items() if v is None)
    return names


def _generate(work: Path) -> None:
    """mutmut's mutant generation step alone (no test run): new or changed functions get new mutants
    (untested), unchanged ones keep their results."""
    script = ("from pathlib import Path\n"
              "from mutmut.__main__ import create_mutants, store_lines_covered_by_tests\n"
              "from mutmut.utils.file_utils import copy_also_copy_files, copy_src_dir, setup_source_paths\n"
              "Path('mutants').mkdir(exist_ok=True)\n"
              "copy_src_dir(); copy_also_copy_files(); setup_source_paths(); store_lines_covered_by_tests()\n"
              "create_mutants(1)\n")
    subprocess.run([sys.executable, "-c", script], cwd=work, env=_env(), check=True, capture_output=True)


def _results(work: Path) -> dict[Path, dict]:
    """Each mutant file's meta (results by mutant, hashes by function) of a scratch copy."""
    return {m: json.loads(m.read_text()) for m in sorted((work / "mutants").rglob("*.meta"))}


def _restore_results(work: Path, before: dict[Path, dict], rerun: set[str]) -> int:
    """Give back the results a resumed run reset: mutmut 3.10 resets every result when the test selection
    changes (a test file added to :data:`MODULES`), although tests added can only kill more. A mutant not
    rerun whose function is unchanged gets its earlier result again; returns how many did."""
    restored = 0
    for meta, old in before.items():
        if not meta.exists():
            continue
        new = json.loads(meta.read_text())
        hashes = old["hash_by_function_name"]
        same = {f for f, h in new["hash_by_function_name"].items() if hashes.get(f) == h}
        for key, code in old["exit_code_by_key"].items():
            function = _function_of(key)
            if (code is not None and key not in rerun and function in same
                    and new["exit_code_by_key"].get(key, 0) is None):
                new["exit_code_by_key"][key] = code
                restored += 1
        meta.write_text(json.dumps(new))
    return restored


def resume(work: Path, children: int, sample: int | None = None, sample_seed: int = 0) -> dict[str, object]:
    """Copy the current ``src/`` and ``tests/`` into a kept scratch copy, and rerun its survivors (and,
    with ``sample``, a seeded random sample of its untested mutants: those of a run cut short, and those
    of functions changed since, which mutmut resets)."""
    module = work.name
    if module not in MODULES:
        raise SystemExit(f"error: {work} is not a scratch copy of a module (its name must be one of "
                         f"{', '.join(MODULES)})")
    for part in ("src", "tests"):
        shutil.rmtree(work / part)
        shutil.copytree(ROOT / part, work / part, ignore=shutil.ignore_patterns("__pycache__"))
    write_config(work, module)  # tests added to the module's list since the copy was made judge it too
    before = _results(work)
    _generate(work)
    results = subprocess.run([sys.executable, "-m", "mutmut", "results"], cwd=work, env=_env(),
                             capture_output=True, text=True, check=False).stdout
    survivors = [line.strip().split(":")[0] for line in results.splitlines()
                 if line.strip().endswith(("survived", "no tests"))]
    extra: list[str] = []
    if sample:
        left = unchecked_mutants(work)
        extra = sorted(random.Random(sample_seed).sample(left, min(sample, len(left))))
    names = survivors + extra
    seconds = _mutmut_run(work, children, names) if names else 0.0
    restored = _restore_results(work, before, set(names))
    row = {"module": module, "files": MODULES[module][0], "tests": MODULES[module][1],
           "seconds": round(seconds, 1), "resumed_survivors": len(survivors), "restored": restored,
           **rescore(work)}
    if extra:
        row.update(untested_sampled=extra)
    return row


def score(work: Path, stats: dict[str, int], results: str, mutmut: list[str], env: dict[str, str]) -> dict:
    """The raw score and the score over non-equivalent mutants, with each survivor's changed line."""
    killed = stats["killed"] + stats["timeout"] + stats["segfault"]
    judged = killed + stats["survived"] + stats["no_tests"] + stats["suspicious"]
    surviving = [line.strip().split(":")[0] for line in results.splitlines()
                 if line.strip().endswith(("survived", "no tests"))]
    cache_file = work / "changed-lines.json"  # a mutant's diff never changes: ask mutmut once per name
    known = json.loads(cache_file.read_text()) if cache_file.exists() else {}
    lines = {name: known[name] if name in known else _changed_line(work, mutmut, env, name)
             for name in surviving}
    cache_file.write_text(json.dumps({**known, **lines}))
    equivalent = {name: reason for name, line in lines.items() if (reason := equivalent_reason(line))}
    rest = judged - len(equivalent)
    return {**stats, "score": killed / judged if judged else None, "equivalent": len(equivalent),
            "score_non_equivalent": killed / rest if rest else None,
            "surviving": {name: {"line": lines[name], "equivalent": equivalent.get(name)}
                          for name in surviving}}


def _row(module: str, row: dict) -> str:
    def pct(v: float | None) -> str:
        return "n/a" if v is None else f"{100 * v:.1f}%"

    line = (f"{module:12s} {row['total']:7d} {row['killed'] + row['timeout']:6d} {row['survived']:8d} "
            f"{row['no_tests']:8d} {pct(row['score']):>6s} {row['equivalent']:5d} "
            f"{pct(row['score_non_equivalent']):>6s} {row.get('seconds', 0):6.0f}")
    if "sampled" in row:
        n = row["sampled"] - row["equivalent"]
        lo, hi = wilson(row["killed"] + row["timeout"] + row["segfault"], n)
        line += (f"  (sample of {row['sampled']} of {row['population']} mutants, seed {row['sample_seed']}: "
                 f"non-equivalent score 95 % interval {pct(lo)}-{pct(hi)})")
    return line


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float | None, float | None]:
    """The 95 % Wilson score interval of a proportion k / n."""
    if n <= 0:
        return None, None
    p = k / n
    mid, half = p + z * z / (2 * n), z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return (mid - half) / (1 + z * z / n), (mid + half) / (1 + z * z / n)


def rescore(work: Path) -> dict:
    """Score a kept scratch copy (after a run, or while one runs: the mutants tested so far)."""
    mutmut = [sys.executable, "-m", "mutmut"]
    env = _env()
    subprocess.run([*mutmut, "export-cicd-stats"], cwd=work, env=env, capture_output=True, check=False)
    stats_file = work / "mutants" / "mutmut-cicd-stats.json"
    if not stats_file.exists():
        tail = (work / "mutmut-run.log").read_text()[-2000:] if (work / "mutmut-run.log").exists() else ""
        raise RuntimeError(f"mutmut gave no statistics in {work}; the end of its log:\n{tail}")
    stats = json.loads(stats_file.read_text())
    results = subprocess.run([*mutmut, "results"], cwd=work, env=env, capture_output=True, text=True,
                             check=False).stdout
    return score(work, stats, results, mutmut, env)


def _save_row(summary_file: Path, module: str, row: dict) -> None:
    summary_file.parent.mkdir(parents=True, exist_ok=True)
    summary = json.loads(summary_file.read_text()) if summary_file.exists() else {}
    summary[module] = row
    tmp = summary_file.with_suffix(".tmp")
    tmp.write_text(json.dumps(summary, indent=1))
    tmp.replace(summary_file)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("modules", nargs="*",
                        help=f"modules to mutate (default: all of {', '.join(MODULES)})")
    parser.add_argument("--list", action="store_true", help="print the modules and their tests")
    parser.add_argument("--children", type=int, default=1, help="parallel mutmut workers (default 1)")
    parser.add_argument("--keep", action="store_true", help="keep the scratch copies (printed)")
    parser.add_argument("--out", type=Path, default=ROOT / "out" / "mutation")
    parser.add_argument("--sample", type=int, metavar="N",
                        help="test a seeded random sample of N mutants per module (an estimate)")
    parser.add_argument("--sample-seed", type=int, default=0)
    parser.add_argument("--resume", type=Path, metavar="DIR",
                        help="copy the current src/ and tests/ into a kept scratch copy; rerun its survivors")
    parser.add_argument("--rescore", type=Path, metavar="DIR",
                        help="only score a kept scratch copy of one module (e.g. a run still going)")
    args = parser.parse_args(argv)
    if args.rescore or args.resume:
        row = (resume(args.resume, args.children, args.sample, args.sample_seed) if args.resume
               else rescore(args.rescore))
        name = (args.resume or args.rescore).name
        print(_row(name, row))
        if args.resume:
            _save_row(args.out / "summary.json", name, row)
        for name, info in row["surviving"].items():
            print(f"  {'equivalent' if info['equivalent'] else 'SURVIVED  '} {name}: {info['line'][:90]}")
        return 0
    if args.list:
        for name, (files, tests) in MODULES.items():
            print(f"{name:12s} {' '.join(files)}\n{'':12s} judged by {' '.join(tests)}")
        return 0
    unknown = [m for m in args.modules if m not in MODULES]
    if unknown:
        parser.error(f"unknown module(s) {', '.join(unknown)}; choose from {', '.join(MODULES)}")
    where = Path(tempfile.mkdtemp(prefix="wamival-mutation-"))
    args.out.mkdir(parents=True, exist_ok=True)
    summary_file = args.out / "summary.json"
    print(f"{'module':12s} {'mutants':>7s} {'killed':>6s} {'survived':>8s} {'no tests':>8s} {'score':>6s} "
          f"{'equiv':>5s} {'non-eq':>6s} {'s':>6s}")
    try:
        for module in args.modules or list(MODULES):
            row = run_module(module, where, args.children, args.sample, args.sample_seed)
            _save_row(summary_file, module, row)
            print(_row(module, row), flush=True)
    finally:
        if args.keep:
            print(f"scratch copies kept in {where}")
        else:
            shutil.rmtree(where, ignore_errors=True)
    print(f"summary: {summary_file}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
