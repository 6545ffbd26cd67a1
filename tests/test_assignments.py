"""tools/make_assignment.py: blanked functions keep their signature and docstring, and every exercise's grading
tests fail on the blanked copy (the suite itself shows that they pass on the original)."""

import ast
import concurrent.futures
import csv
import inspect
import os
import re
import shutil
import subprocess
import sys

import pytest

from tools import grade, mutants
from tools import make_assignment as ma

ROOT = ma.ROOT
NO_PLUGINS = dict(os.environ, PYTEST_DISABLE_PLUGIN_AUTOLOAD="1")  # the tests need none: seconds per run saved


def test_blank_keeps_the_signature_decorators_and_docstring():
    source = ('class A:\n    @staticmethod\n    def f(x, y=2):\n        """Add."""\n        z = x + y\n'
              '        return z\n\ndef g():\n    return 1\n\n\ndef h():\n    """Keep me."""\n    return 2\n')
    out = ma.blank(source, ["A.f", "g"])
    namespace = {}
    exec(out, namespace)
    with pytest.raises(NotImplementedError, match="A.f"):
        namespace["A"].f(1)
    with pytest.raises(NotImplementedError, match="g: your code"):
        namespace["g"]()
    assert namespace["h"]() == 2 and namespace["A"].f.__doc__ == "Add." and namespace["h"].__doc__ == "Keep me."
    assert "@staticmethod\n    def f(x, y=2):" in out
    with pytest.raises(ValueError, match="no function 'A.nope'"):
        ma.blank(source, ["A.nope"])


def _selected(test_file, expr):
    """The test functions of `test_file` that `-k expr` selects (expr: names joined by ' or ')."""
    tree = ast.parse(open(os.path.join(ROOT, test_file)).read())
    names = [n.name for n in tree.body if isinstance(n, ast.FunctionDef) and n.name.startswith("test_")]
    return [n for n in names if any(term.strip().lower() in n.lower() for term in expr.split(" or "))]


@pytest.mark.parametrize("name", sorted(ma.ASSIGNMENTS))
def test_every_exercise_names_real_functions_and_grading_tests(name):
    script, functions, test_file, expr = ma.ASSIGNMENTS[name]
    tree = ast.parse(open(os.path.join(ROOT, script)).read())
    for function in functions:
        assert ma.find_function(tree, function) is not None, function
    assert len(_selected(test_file, expr)) >= 3
    doc = open(os.path.join(ROOT, "docs", "assignments.md")).read()
    assert f'python -m pytest {test_file} -k "{expr}"' in doc and all(f"`{f}`" in doc for f in functions)


def test_the_command_line_refuses_bad_input(tmp_path):
    tool = os.path.join(ROOT, "tools", "make_assignment.py")
    for argv, message in ((["--out", str(tmp_path / "a"), "nope.py", "f"], "SCRIPT"),
                          (["--out", str(tmp_path / "b"), "dreamer.py", "Nope.f"], "no function"),
                          (["--out", tool, "--assignment", "dreamer"], "exists and is not an empty folder")):
        done = subprocess.run([sys.executable, tool, *argv], capture_output=True, text=True)
        assert done.returncode == 2 and message in done.stderr and "Traceback" not in done.stderr
    assert inspect.getdoc(ma.make_assignment)


def test_the_handout_gives_each_answer_s_size_as_make_assignment_counts_it():
    page = " ".join(open(os.path.join(ROOT, "docs", "assignments.md")).read().split())
    sizes = re.search(r"the answers are (.*?) lines of code", page).group(1)  # "19 (envs), 29 (dreamer), ..."
    assert {name: int(n) for n, name in re.findall(r"(\d+) \((\w+)\)", sizes)} == {
        name: ma.answer_size(script, functions) for name, (script, functions, _, _) in ma.ASSIGNMENTS.items()}


def test_the_handout_gives_each_grading_commands_number_of_tests():
    text = open(os.path.join(ROOT, "docs", "assignments.md")).read()
    commands = re.findall(r"^Grade: `python -m pytest (\S+) -k \"(.+)\"`", text, re.M)  # in the page's order
    said = re.search(r"each grading command runs (.*?) tests in", " ".join(text.split())).group(1)  # "21, 17, ..."
    runs = "; ".join(f"pytest.main(['--collect-only', '-q', '-o', 'addopts=', {f!r}, '-k', {k!r}])"
                     for f, k in commands)
    done = subprocess.run([sys.executable, "-c", "import pytest; " + runs], cwd=ROOT, capture_output=True, text=True,
                          env=NO_PLUGINS)  # one process collects all five: torch is imported once
    collected = re.findall(r"^(\d+)/\d+ tests collected", done.stdout, re.M)
    assert len(commands) == len(ma.ASSIGNMENTS) and re.findall(r"\d+", said) == collected


def test_every_planted_bug_still_finds_its_line():
    # tools/mutants.py applies each bug as a substitution of text that must occur exactly once in its module
    for name, module, old, new, test_file, _ in mutants.MUTANTS:
        assert open(os.path.join(ROOT, module)).read().count(old) == 1, name
        assert old != new and os.path.isfile(os.path.join(ROOT, "tests", test_file)), name
    for page in ("README.md", "docs/assignments.md"):  # the pages count the bugs it plants
        counts = re.findall(r"plants (\d+) plausible bugs", open(os.path.join(ROOT, page)).read())
        assert counts == [str(len(mutants.MUTANTS))], page


@pytest.mark.parametrize("name", sorted(ma.ASSIGNMENTS))
def test_no_line_of_the_answer_survives_anywhere_in_the_student_copy(tmp_path, name):
    script, functions, test_file, _ = ma.ASSIGNMENTS[name]
    answers = ma.answer_lines(open(os.path.join(ROOT, script)).read(), functions)
    assert len(answers) >= 10  # the bodies are real code, not a line or two
    report = ma.make_assignment(str(tmp_path), script, functions)
    assert report["left out"] == ["tools/mutants.py"] and os.path.isfile(tmp_path / test_file)
    assert os.path.isfile(tmp_path / "docs" / "assignments.md")  # the handout itself
    for folder, _, names in os.walk(tmp_path):
        for file_name in names:
            try:
                text = open(os.path.join(folder, file_name), encoding="utf-8").read()
            except UnicodeDecodeError:  # weights and figures
                continue
            norm = [" ".join(line.split()) for line in text.splitlines()]
            found = [a for a in answers if any(a in line for line in norm)]
            assert not found, f"{os.path.relpath(os.path.join(folder, file_name), tmp_path)}: {found[:2]}"
    if name == "dreamer":  # the twin in the other world-model script is blanked too
        assert {"transdreamer.py lambda_return", "transdreamer.py kl_loss",
                "transdreamer.py TransDreamer.behaviour_loss"} <= set(report["blanked"])


@pytest.mark.parametrize("name", sorted(ma.ASSIGNMENTS))
def test_the_grading_tests_pass_the_answers_and_fail_with_any_one_function_blanked(tmp_path, name):
    # the answers' copy blanks every other function that holds a line of the answer too (a twin in the other script,
    # a benchmark's independent version): the grading tests must not need one of those
    script, functions, test_file, expr = ma.ASSIGNMENTS[name]
    copies = {}
    if ma.make_assignment(str(tmp_path / "answers"), script, functions)["blanked"]:  # else: the repository itself
        shutil.copy(os.path.join(ROOT, script), tmp_path / "answers" / script)  # a student who wrote the answers
        copies["answers"] = tmp_path / "answers"
    for function in functions:  # a student who wrote all but this one
        ma.make_assignment(str(tmp_path / function), script, [function])
        assert "NotImplementedError" in (tmp_path / function / script).read_text()
        copies[function] = tmp_path / function
    cmd = [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", test_file, "-k", expr]
    env = dict(NO_PLUGINS, OMP_NUM_THREADS="1")  # two runs at a time, a thread each

    def run(folder):
        return subprocess.run(cmd, cwd=folder, env=env, capture_output=True, text=True, timeout=600)

    with concurrent.futures.ThreadPoolExecutor(2) as pool:
        done = dict(zip(copies, pool.map(run, copies.values())))
    for copy, result in done.items():
        if copy == "answers":
            assert result.returncode == 0, result.stdout[-3000:]
        else:  # 1: tests failed (5 would mean none was collected)
            assert result.returncode == 1 and f"{copy}: your code" in result.stdout, (copy, result.stdout[-2000:])


def test_grading_marks_each_submission_by_function_and_survives_broken_ones(tmp_path):
    # four students of the envs exercise: a correct step, one that pays 2 for a ball, one that does not parse and one
    # that loops forever; each is graded, and only the broken function loses its marks
    source = open(os.path.join(ROOT, "envs.py")).read()
    variants = {"right": source, "wrong": source.replace("else 3.0", "else 2.0"),
                "broken": source.replace("def _checked(action, space):", "def _checked(action, space)"),
                "loops": source.replace("        action = _checked(action, self.action_space)\n        self.steps",
                                        "        while True:\n            pass\n        self.steps", 1)}
    assert all(v != source for k, v in variants.items() if k != "right")
    for student, text in variants.items():
        (tmp_path / student).mkdir()
        (tmp_path / student / "envs.py").write_text(text)
    tool = os.path.join(ROOT, "tools", "grade.py")
    out = tmp_path / "grades.csv"
    done = subprocess.run([sys.executable, tool, "envs", *(str(tmp_path / s) for s in variants), "--csv", str(out),
                           "--time-limit", "5"], capture_output=True, text=True, timeout=240)
    assert done.returncode == 0, done.stderr[-2000:]
    rows = {r["student"]: r for r in csv.DictReader(open(out))}
    total = int(rows["right"]["total"])
    assert total >= 10 and {r["total"] for r in rows.values()} == {str(total)}
    assert rows["right"]["passed"] == str(total) and rows["right"]["first failure"] == ""
    assert 0 < int(rows["wrong"]["passed"]) < total and "assert" in rows["wrong"]["first failure"]
    assert rows["broken"]["passed"] == "0" and "does not parse" in rows["broken"]["first failure"]
    assert rows["loops"]["passed"] == "0" and "ran past 5.0 s" in rows["loops"]["first failure"]
    done = subprocess.run([sys.executable, tool, "nope", str(tmp_path / "right")], capture_output=True, text=True)
    assert done.returncode == 2 and "exercise" in done.stderr and "Traceback" not in done.stderr


def test_grading_finds_each_functions_tests_once_per_state_of_the_code(tmp_path, monkeypatch):
    (tmp_path / "a.py").write_text("x = 1\n")
    monkeypatch.setattr(grade.ma, "ROOT", str(tmp_path))
    found = []
    monkeypatch.setattr(grade, "tests_of_each_function", lambda *args: found.append(1) or {"f": ["test_f"]})
    for _ in range(2):  # the second run reads the first's list
        assert grade.known_tests(None, ["a.py"], "envs", 5.0, None) == {"f": ["test_f"]}
    assert len(found) == 1
    (tmp_path / "a.py").write_text("x = 2\n")  # changed code: its tests are found again
    grade.known_tests(None, ["a.py"], "envs", 5.0, None)
    assert len(found) == 2 and len(os.listdir(tmp_path / "runs" / "grades")) == 2
