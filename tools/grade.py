"""Grade students' functions with the repository's own tests, one function at a time.

    python tools/grade.py dreamer ~/submissions/alice/dreamer.py ~/submissions/bob/     # a file or a folder each
    python tools/grade.py splt submissions/* --csv grades.csv --time-limit 10

For exercise NAME of docs/assignments.md (`make_assignment.py --list` names them), each submission is the
student's copy of the exercise's script (or a folder holding it). Each of the exercise's functions is graded on its
own: the student's version of that one function goes into a fresh copy of this repository, the other functions
stay the reference ones, and the tests that grade it run there, never the student's tests. The tests that grade a
function are the exercise's tests that fail when that function alone is blanked, found first on the reference and
kept in runs/grades/ for later runs on the same code.

A submission that does not parse, lacks a function, raises, or loops forever (`--time-limit` seconds per test)
loses that function's marks and nothing else (the per-test limit needs a Unix signal; on Windows only the
whole run is limited). Prints a table (student, function, passed / total, the first
failure's message) and writes it as CSV (`--csv`, default runs/grades/NAME.csv).
"""

import argparse
import ast
import csv
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import xml.etree.ElementTree as ET
from concurrent.futures import ThreadPoolExecutor

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import make_assignment as ma  # noqa: E402

# imported by pytest in the graded copy (-p grade_limit): every test gets at most GRADE_TIME_LIMIT seconds
LIMIT_PLUGIN = '''import os, signal
import pytest

timed_out = []  # after one test ran past the limit the function loops: the rest fail at once


def pytest_runtest_setup(item):
    if timed_out:
        raise TimeoutError(f"not run: {timed_out[0]} ran past the time limit (an endless loop?)")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_call(item):
    limit = float(os.environ["GRADE_TIME_LIMIT"])

    def stop(signum, frame):
        timed_out.append(item.name)
        raise TimeoutError(f"the test ran past {limit} s (an endless loop?)")
    if not hasattr(signal, "setitimer"):  # Windows: no per-test limit, only the whole run's
        yield
        return
    signal.signal(signal.SIGALRM, stop)
    signal.setitimer(signal.ITIMER_REAL, limit)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
'''


def function_lines(source, name):
    """(first, last) 0-based line span of function `name` with its decorators, or None."""
    node = ma.find_function(ast.parse(source), name)
    if node is None:
        return None
    return min([node.lineno] + [d.lineno for d in node.decorator_list]) - 1, node.end_lineno


def replaced(reference, submission, name):
    """The reference script with function `name` taken from the submission's source (re-indented to its place)."""
    ref_lines, sub_lines = reference.splitlines(keepends=True), submission.splitlines(keepends=True)
    (a, b), (c, d) = function_lines(reference, name), function_lines(submission, name)
    shift = (len(ref_lines[a]) - len(ref_lines[a].lstrip())) - (len(sub_lines[c]) - len(sub_lines[c].lstrip()))
    body = [(" " * shift + line) if shift > 0 else line[-shift:] if line.strip() else line for line in sub_lines[c:d]]
    return "".join(ref_lines[:a] + body + ref_lines[b:])


def run_tests(folder, test_file, tests, time_limit):
    """{test id: None if it passed, else the first line of its failure} for the node ids `tests` (or an -k
    expression), run in `folder`."""
    report = os.path.join(folder, "grade_report.xml")
    selection = ["-k", tests] if isinstance(tests, str) else [f"{test_file}::{t}" for t in tests]
    cmd = [sys.executable, "-m", "pytest", "-q", "-o", "addopts=", "-p", "no:cacheprovider", "-p", "grade_limit",
           f"--junitxml={report}", *([test_file] if isinstance(tests, str) else []), *selection]
    env = dict(os.environ, GRADE_TIME_LIMIT=str(time_limit), PYTHONPATH=folder, OMP_NUM_THREADS="1",
               PYTEST_DISABLE_PLUGIN_AUTOLOAD="1")  # only grade_limit: no plugin installed here changes a grade
    try:
        subprocess.run(cmd, cwd=folder, env=env, capture_output=True, text=True,
                       timeout=60 + 100 * time_limit)  # a backstop: the plugin stops each test first
    except subprocess.TimeoutExpired:
        return {t: "the run did not finish" for t in (tests if not isinstance(tests, str) else [])}
    if not os.path.isfile(report):
        return {t: "pytest wrote no report" for t in (tests if not isinstance(tests, str) else [])}
    out = {}
    for case in ET.parse(report).getroot().iter("testcase"):
        problem = next((c for c in case if c.tag in ("failure", "error")), None)
        message = None if problem is None else (problem.get("message") or problem.text or "failed").strip()
        out[case.get("name")] = None if message is None else message.splitlines()[0][:160]
    return out


def graded_copy(work, reference_files, script, text):
    """A fresh copy of the repository in `work` with `script` holding `text`; returns its folder."""
    folder = tempfile.mkdtemp(dir=work)
    for rel in reference_files:
        os.makedirs(os.path.dirname(os.path.join(folder, rel)) or folder, exist_ok=True)
        shutil.copy2(os.path.join(ma.ROOT, rel), os.path.join(folder, rel))
    with open(os.path.join(folder, script), "w") as f:
        f.write(text)
    with open(os.path.join(folder, "grade_limit.py"), "w") as f:
        f.write(LIMIT_PLUGIN)
    return folder


def tests_of_each_function(work, files, exercise, time_limit, pool):
    """{function: the exercise's tests that fail when it alone is blanked (on the reference)}."""
    script, functions, test_file, expr = ma.ASSIGNMENTS[exercise]
    reference = open(os.path.join(ma.ROOT, script)).read()
    runs = [pool.submit(run_tests, graded_copy(work, files, script, ma.blank(reference, [name])), test_file, expr,
                        time_limit) for name in functions]
    return {name: sorted(t for t, failure in run.result().items() if failure) for name, run in zip(functions, runs)}


def known_tests(work, files, exercise, time_limit, pool):
    """tests_of_each_function, kept in runs/grades/ under a digest of the repository's code and tests: a later
    grading run of the unchanged repository skips finding them (the larger part of grading one submission)."""
    digest = hashlib.sha256(f"{exercise} {sys.version}".encode())
    for rel in sorted(files):
        digest.update(rel.encode() + open(os.path.join(ma.ROOT, rel), "rb").read())
    path = os.path.join(ma.ROOT, "runs", "grades", f".tests_{exercise}_{digest.hexdigest()[:16]}.json")
    try:
        return json.load(open(path))
    except (OSError, ValueError):
        tests = tests_of_each_function(work, files, exercise, time_limit, pool)
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(path + ".tmp", "w") as f:
            json.dump(tests, f)
        os.replace(path + ".tmp", path)  # atomic: a stopped run leaves no half-written list
        return tests


def grade_one(work, files, exercise, path, tests, time_limit, pool):
    """Rows (student, function, passed, total, first failure) of one submission, its functions graded at once."""
    script, functions, test_file, _ = ma.ASSIGNMENTS[exercise]
    reference = open(os.path.join(ma.ROOT, script)).read()
    student = os.path.basename(os.path.normpath(path)) if os.path.isdir(path) else path
    source_path = os.path.join(path, script) if os.path.isdir(path) else path
    try:
        source = open(source_path).read()
        ast.parse(source)
        problem = None
    except OSError as e:
        problem = f"no readable {script} in the submission: {type(e).__name__}"
    except (SyntaxError, ValueError) as e:
        problem = f"the submission does not parse: {type(e).__name__}: {e}"
    if problem:
        return [(student, name, 0, len(tests[name]), problem) for name in functions]
    runs = {name: pool.submit(run_tests, graded_copy(work, files, script, replaced(reference, source, name)),
                              test_file, tests[name], time_limit)
            for name in functions if function_lines(source, name) is not None}
    rows = []
    for name in functions:
        total = len(tests[name])
        if name not in runs:
            rows.append((student, name, 0, total, f"no function {name} in {source_path}"))
            continue
        results = runs[name].result()
        failures = [f for f in (results.get(t, "not run (the copy did not import?)") for t in tests[name]) if f]
        rows.append((student, name, total - len(failures), total, failures[0] if failures else ""))
    return rows


def grade(exercise, submissions, time_limit=10.0, jobs=2):
    """Rows (student, function, passed, total, first failure) for each submission and function."""
    files = [f for f in ma.repository_files()  # the code and the test settings: what the tests import
             if (f.endswith(".py") or f == "pyproject.toml") and f not in ma.INSTRUCTOR_ONLY]
    with tempfile.TemporaryDirectory() as work, ThreadPoolExecutor(jobs) as pool:
        tests = known_tests(work, files, exercise, time_limit, pool)
        return [row for path in submissions for row in grade_one(work, files, exercise, path, tests, time_limit, pool)]


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("exercise", help=f"one of {', '.join(sorted(ma.ASSIGNMENTS))}")
    p.add_argument("submissions", nargs="+", help="the student's script, or a folder holding it, each")
    p.add_argument("--csv", help="where to write the table (default runs/grades/EXERCISE.csv)")
    p.add_argument("--time-limit", type=float, default=10.0, help="seconds per test (default 10)")
    p.add_argument("--jobs", type=int, default=2, help="test runs at once (default 2: one per core)")
    o = p.parse_args()
    if o.exercise not in ma.ASSIGNMENTS:
        p.error(f"exercise: {o.exercise!r} is none of {', '.join(sorted(ma.ASSIGNMENTS))}")
    if not o.time_limit > 0 or o.jobs < 1:
        p.error(f"--time-limit must be positive and --jobs at least 1, got {o.time_limit} and {o.jobs}")
    missing = [s for s in o.submissions if not os.path.exists(s)]
    if missing:
        p.error(f"submissions: no file or folder {missing[0]!r}")
    rows = grade(o.exercise, o.submissions, o.time_limit, o.jobs)
    out = o.csv or os.path.join(ma.ROOT, "runs", "grades", f"{o.exercise}.csv")
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    with open(out, "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["student", "function", "passed", "total", "first failure"])
        writer.writerows(rows)
    width = max(len(r[0]) for r in rows)
    for student, name, passed, total, failure in rows:
        print(f"{student:<{width}}  {name:<28} {passed:>2} / {total:<2} {failure}")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
