"""Write a student copy of the repository with chosen functions blanked out.

    python tools/make_assignment.py --out DIR SCRIPT FUNCTION [FUNCTION ...]
    python tools/make_assignment.py --out ~/hw1 dreamer.py kl_loss lambda_return Dreamer.behaviour_loss
    python tools/make_assignment.py --out ~/hw1 --assignment dreamer      # an exercise of docs/assignments.md
    python tools/make_assignment.py --list                                # those exercises

Copies the repository (its tracked files, or every file but runs/ and .git/ outside a git checkout) to DIR and
replaces the body of each named function of SCRIPT (a method as Class.method) by
`raise NotImplementedError(...)`, keeping its signature, decorators and docstring. The grading tests of each
exercise then fail until the student's code is right: `python -m pytest -k "..."` as docs/assignments.md gives.

No answer survives elsewhere in the copy: every function of another Python file that holds a line of a blanked
body (whitespace-normalised, at least 20 characters) is blanked too, such as the twin in the other world-model
script, and a file that holds one outside any function is left out, as are the instructor's tools (`mutants.py`
quotes the lines it mutates). The tool prints what it blanked and left out besides the exercise.
"""

import argparse
import ast
import os
import shutil
import subprocess

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
INSTRUCTOR_ONLY = ("tools/mutants.py",)  # never in a student copy: it quotes the correct lines
HANDOUT = os.path.join(ROOT, "docs", "assignments.md")  # always in the copy: what it shows is given, not an answer

# name: (script, functions to write, the grading tests' file and -k expression); docs/assignments.md explains each
ASSIGNMENTS = {
    "envs": ("envs.py", ["HiddenOrderBalls.step"], "tests/test_envs.py", "balls"),
    "dreamer": ("dreamer.py", ["kl_loss", "lambda_return", "Dreamer.behaviour_loss"], "tests/test_dreamer.py",
                "kl or lambda or free_nats or actor_loss or critic_loss or behaviour_loss"),
    "transdreamer": ("transdreamer.py", ["episode_mask", "TSSM.context", "TransDreamer.imagine"],
                     "tests/test_transdreamer.py", "changing_step or episode_start or cached_imagination or "
                     "context_recomputed or parallel_context or own_episode_history or samples_the_prior"),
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


def _body_start(node):
    """The index of a function's first line after its docstring (the lines `blank` keeps end there)."""
    body = node.body
    has_doc = isinstance(body[0], ast.Expr) and isinstance(getattr(body[0], "value", None), ast.Constant) \
        and isinstance(body[0].value.value, str)
    return body[0].end_lineno if has_doc else body[0].lineno - 1


def blank(source, names):
    """`source` with each function in `names` reduced to its signature, docstring and a NotImplementedError."""
    tree, lines = ast.parse(source), source.splitlines(keepends=True)
    spans = []
    for name in names:
        node = find_function(tree, name)
        if node is None:
            raise ValueError(f"no function {name!r} (a top-level function, or Class.method)")
        indent = " " * node.body[0].col_offset
        spans.append((_body_start(node), node.end_lineno, f'{indent}raise NotImplementedError("{name}: your code here '
                                                          f'(docs/assignments.md)")\n'))
    for first, last, text in sorted(spans, reverse=True):  # bottom up: earlier line numbers stay valid
        lines[first:last] = [text]
    return "".join(lines)


def _norm(line):
    return " ".join(line.split())


def _functions(tree):
    """(qualified name, FunctionDef) of every top-level function and method of a module."""
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            yield node.name, node
        if isinstance(node, ast.ClassDef):
            for sub in node.body:
                if isinstance(sub, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    yield f"{node.name}.{sub.name}", sub


def answer_lines(source, names):
    """The lines of the bodies that `blank(source, names)` removes, whitespace-normalised, of 20 characters or more,
    except those the blanked script still shows elsewhere (a boilerplate line of another function) and those the
    handout gives (`with frozen(self.wm):`)."""
    lines, removed = source.splitlines(), set()
    for name, node in _functions(ast.parse(source)):
        if name in names:
            first = _body_start(node)
            removed |= {_norm(line) for line in lines[first:node.end_lineno]}
    shown = blank(source, names) + "\n" + open(HANDOUT, encoding="utf-8").read()
    return {line for line in removed if len(line) >= 20} - leaking(shown, removed)


def answer_size(script, names):
    """Lines of code (no blank or comment-only line) of the bodies that `blank` removes: the answer's size."""
    source = open(os.path.join(ROOT, script)).read()
    lines, tree = source.splitlines(), ast.parse(source)
    nodes = [find_function(tree, name) for name in names]
    body = [line for n in nodes for line in lines[_body_start(n):n.end_lineno]]
    return sum(1 for line in body if line.strip() and not line.strip().startswith("#"))


def leaking(text, answers):
    """The answer lines that some line of `text` contains."""
    norm = [_norm(line) for line in text.splitlines()]
    return {a for a in answers if any(a in line for line in norm)}


def without_answers(rel, text, answers):
    """`text` of file `rel` with every function that holds an answer line blanked, and the names blanked; None when
    an answer line stands outside any function (the file is then left out of the copy)."""
    if not leaking(text, answers):
        return text, []
    if not rel.endswith(".py") or rel.startswith("tests/"):  # a grading test is never blanked
        return None, []
    lines = text.splitlines()
    names = [name for name, node in _functions(ast.parse(text))
             if leaking("\n".join(lines[node.lineno - 1:node.end_lineno]), answers)]
    text = blank(text, names)
    return (None, []) if leaking(text, answers) else (text, names)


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
    """Write the student copy to `out` (which must not exist yet or be empty); returns what else it blanked
    (`"file name"`) and left out."""
    path = os.path.join(ROOT, script)
    if not script.endswith(".py") or not os.path.isfile(path):
        raise ValueError(f"SCRIPT: no Python file {script!r} in the repository")
    blanked = blank(open(path).read(), names)
    if os.path.isfile(out) or os.path.exists(out) and os.listdir(out):
        raise ValueError(f"--out: {out} exists and is not an empty folder")
    answers, report = answer_lines(open(path).read(), names), {"blanked": [], "left out": []}
    for rel in repository_files():
        if rel in INSTRUCTOR_ONLY:
            report["left out"].append(rel)
            continue
        dest = os.path.join(out, rel)
        os.makedirs(os.path.dirname(dest) or out, exist_ok=True)
        if rel == script:
            text, also = blanked, []
        else:
            try:
                text, also = without_answers(rel, open(os.path.join(ROOT, rel), encoding="utf-8").read(), answers)
            except (UnicodeDecodeError, SyntaxError):  # weights, figures: no source to hold an answer
                shutil.copy2(os.path.join(ROOT, rel), dest)
                continue
        if text is None:
            report["left out"].append(rel)
            continue
        report["blanked"] += [f"{rel} {name}" for name in also]
        with open(dest, "w", encoding="utf-8") as f:
            f.write(text)
    return report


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
            print(f"{name}: {script} {' '.join(functions)} ({answer_size(script, functions)} lines of code in the "
                  f"reference's bodies)\n    grade: python -m pytest {tests} -k \"{expr}\"")
        return
    if o.assignment:
        if o.script:
            p.error("give either --assignment or SCRIPT FUNCTION..., not both")
        o.script, o.functions = ASSIGNMENTS[o.assignment][:2]
    if not o.out or not o.script or not o.functions:
        p.error("--out DIR and SCRIPT FUNCTION... (or --assignment NAME) are required")
    try:
        report = make_assignment(o.out, o.script, o.functions)
    except ValueError as e:
        p.error(str(e))
    print(f"wrote a student copy to {o.out} with {', '.join(o.functions)} of {o.script} to write")
    for what, items in report.items():
        if items:
            print(f"{what}, as they hold lines of the answer: {', '.join(items)}")
    if o.assignment:
        _, _, tests, expr = ASSIGNMENTS[o.assignment]
        print(f"grade it with: cd {o.out} && python -m pytest {tests} -k \"{expr}\"")


if __name__ == "__main__":
    main()
