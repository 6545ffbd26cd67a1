"""Write a student copy of the repository with chosen functions blanked out.

    python tools/make_assignment.py --out DIR SCRIPT FUNCTION [FUNCTION ...]
    python tools/make_assignment.py --out ~/hw1 dreamer.py kl_loss lambda_return Dreamer.behaviour_loss
    python tools/make_assignment.py --out ~/hw1 --assignment dreamer      # an exercise of docs/assignments.md
    python tools/make_assignment.py --list                                # those exercises

Copies the repository (its tracked files, or every file but runs/ and .git/ outside a git checkout) to DIR and
replaces the body of each named function of SCRIPT (a method as Class.method) by
`raise NotImplementedError(...)`, keeping its signature, decorators and docstring. The grading tests of each
exercise then fail until the student's code is right: `python -m pytest -k "..."` as docs/assignments.md gives.
"""

import argparse
import ast
import os
import shutil
import subprocess

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))

# name: (script, functions to write, the grading tests' file and -k expression); docs/assignments.md explains each
ASSIGNMENTS = {
    "envs": ("envs.py", ["HiddenOrderBalls.step"], "tests/test_envs.py", "balls"),
    "dreamer": ("dreamer.py", ["kl_loss", "lambda_return", "Dreamer.behaviour_loss"], "tests/test_dreamer.py",
                "kl or lambda or free_nats or actor_loss or critic_loss or behaviour_loss"),
    "transdreamer": ("transdreamer.py", ["episode_mask", "TSSM.context", "TransDreamer.imagine"],
                     "tests/test_transdreamer.py",
                     "changing_step or episode_start or cached_imagination or context_recomputed or parallel_context"),
    "trajectory_transformer": ("trajectory_transformer.py", ["Discretizer.encode", "tt_loss", "beam_search",
                                                             "Planner.plan"],
                               "tests/test_trajectory_transformer.py",
                               "round_trip or quantile or bin_edge or clip or loss or beam or plan"),
    "splt": ("splt.py", ["all_latent_codes", "bernoulli_kl", "robust_choice", "Planner.rollout"], "tests/test_splt.py",
             "latent_codes or robust_choice or bernoulli or planner or rollout or policy_major or plan"),
}


def find_function(tree, name):
    """The FunctionDef of `name` (`f` or `Class.f`) at the top level of a module, or None."""
    parts = name.split(".")
    if len(parts) > 2:
        return None
    scope = tree.body
    if len(parts) == 2:
        cls = next((n for n in scope if isinstance(n, ast.ClassDef) and n.name == parts[0]), None)
        if cls is None:
            return None
        scope = cls.body
    return next((n for n in scope if isinstance(n, (ast.FunctionDef, ast.AsyncFunctionDef)) and n.name == parts[-1]),
                None)


def blank(source, names):
    """`source` with each function in `names` reduced to its signature, docstring and a NotImplementedError."""
    tree, lines = ast.parse(source), source.splitlines(keepends=True)
    spans = []
    for name in names:
        node = find_function(tree, name)
        if node is None:
            raise ValueError(f"no function {name!r} (a top-level function, or Class.method)")
        body = node.body
        has_doc = isinstance(body[0], ast.Expr) and isinstance(getattr(body[0], "value", None), ast.Constant) \
            and isinstance(body[0].value.value, str)
        first = body[0].end_lineno if has_doc else body[0].lineno - 1  # lines kept: up to the docstring's end
        indent = " " * body[0].col_offset
        spans.append((first, node.end_lineno, f'{indent}raise NotImplementedError("{name}: your code here '
                                              f'(docs/assignments.md)")\n'))
    for first, last, text in sorted(spans, reverse=True):  # bottom up: earlier line numbers stay valid
        lines[first:last] = [text]
    return "".join(lines)


def repository_files():
    """Paths (relative to the root) of the files a student copy holds."""
    try:
        out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
        files = [f for f in out.splitlines() if os.path.isfile(os.path.join(ROOT, f))]
        if files:
            return files
    except (OSError, subprocess.CalledProcessError):
        pass
    files = []
    for folder, dirs, names in os.walk(ROOT):
        dirs[:] = [d for d in dirs if d not in (".git", "runs", "__pycache__")]
        files += [os.path.relpath(os.path.join(folder, n), ROOT) for n in names]
    return files


def make_assignment(out, script, names):
    """Write the student copy to `out` (which must not exist yet or be empty)."""
    path = os.path.join(ROOT, script)
    if not script.endswith(".py") or not os.path.isfile(path):
        raise ValueError(f"SCRIPT: no Python file {script!r} in the repository")
    blanked = blank(open(path).read(), names)
    if os.path.exists(out) and os.listdir(out):
        raise ValueError(f"--out: {out} exists and is not empty")
    for rel in repository_files():
        os.makedirs(os.path.dirname(os.path.join(out, rel)) or out, exist_ok=True)
        shutil.copy2(os.path.join(ROOT, rel), os.path.join(out, rel))
    with open(os.path.join(out, script), "w") as f:
        f.write(blanked)


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", help="folder for the student copy (new or empty)")
    p.add_argument("--assignment", choices=sorted(ASSIGNMENTS), help="an exercise of docs/assignments.md")
    p.add_argument("--list", action="store_true", help="print the exercises and their grading tests")
    p.add_argument("script", nargs="?", help="the script whose functions to blank, e.g. dreamer.py")
    p.add_argument("functions", nargs="*", help="function names; methods as Class.method")
    o = p.parse_args()
    if o.list:
        for name, (script, functions, tests, expr) in ASSIGNMENTS.items():
            print(f"{name}: {script} {' '.join(functions)}\n    grade: python -m pytest {tests} -k \"{expr}\"")
        return
    if o.assignment:
        if o.script:
            p.error("give either --assignment or SCRIPT FUNCTION..., not both")
        o.script, o.functions = ASSIGNMENTS[o.assignment][:2]
    if not o.out or not o.script or not o.functions:
        p.error("--out DIR and SCRIPT FUNCTION... (or --assignment NAME) are required")
    try:
        make_assignment(o.out, o.script, o.functions)
    except ValueError as e:
        p.error(str(e))
    print(f"wrote a student copy to {o.out} with {', '.join(o.functions)} of {o.script} to write")
    if o.assignment:
        _, _, tests, expr = ASSIGNMENTS[o.assignment]
        print(f"grade it with: cd {o.out} && python -m pytest {tests} -k \"{expr}\"")


if __name__ == "__main__":
    main()
