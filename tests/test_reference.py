"""The reference reads as promised: scripts start at the model and stay short, the pieces dreamer.py and
transdreamer.py share are the same text, and every page's links, files and sizes hold."""

import ast
import glob
import io
import os
import re
import tokenize

import pytest

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
LIMITS = {"dreamer.py": 785, "transdreamer.py": 820, "trajectory_transformer.py": 836, "splt.py": 781}  # no longer
PAGES = ["docs/dreamer.md", "docs/transdreamer.md", "docs/trajectory_transformer.md", "docs/splt.md"]
# what `diff dreamer.py transdreamer.py` must not show: the agent around the world model is one text
SHARED = ["mlp", "Encoder", "Decoder", "Actor", "straight_through_sample", "lambda_return", "frozen", "Replay",
          "to_env_action", "from_env_action", "as_obs", "env_kwargs", "evaluate", "CSV_FIELDS", "save_checkpoint",
          "load_checkpoint", "arg", "flag", "RULES", "require", "RESUMABLE", "check_resume", "parse_args",
          "AGENT._step", "AGENT.behaviour_loss"]


def _read(path):
    return open(os.path.join(ROOT, path), encoding="utf-8").read()


def _pieces(path, agent):
    """Source text of each top-level def, class and assignment, and of the agent class's methods as AGENT.name."""
    src = _read(path)
    out = {}
    for node in ast.parse(src).body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            out[node.name] = ast.get_source_segment(src, node)
        if isinstance(node, ast.Assign) and isinstance(node.targets[0], ast.Name):
            out[node.targets[0].id] = ast.get_source_segment(src, node)
        if isinstance(node, ast.ClassDef) and node.name == agent:
            for sub in node.body:
                if isinstance(sub, ast.FunctionDef):
                    out["AGENT." + sub.name] = ast.get_source_segment(src, sub)
    return out


@pytest.mark.parametrize("name", SHARED)
def test_the_pieces_both_world_model_agents_share_are_the_same_text(name):
    dreamer, trans = _pieces("dreamer.py", "Dreamer"), _pieces("transdreamer.py", "TransDreamer")
    assert dreamer[name] == trans[name], f"{name} differs between dreamer.py and transdreamer.py"


@pytest.mark.parametrize("script", sorted(LIMITS))
def test_a_script_starts_at_the_model_and_stays_short_and_commented(script):
    src = _read(script)
    lines = src.splitlines()
    first_network = next(i + 1 for i, line in enumerate(lines) if re.match(r"class \w+\(nn\.Module\)", line))
    assert first_network <= 160, f"{script}: the first network starts at line {first_network}"
    assert len(lines) <= LIMITS[script], f"{script}: {len(lines)} lines"
    assert max(len(line) for line in lines) <= 120
    assert sum(len(line) > 100 for line in lines) <= 0.05 * len(lines)
    commented = set()
    for tok in tokenize.generate_tokens(io.StringIO(src).readline):
        if tok.type == tokenize.COMMENT:
            commented.add(tok.start[0])
        if tok.type == tokenize.STRING and tok.string.startswith('"""'):
            commented.update(range(tok.start[0], tok.end[0] + 1))
    assert len(commented) >= 0.2 * len(lines), f"{script}: {len(commented)} of {len(lines)} lines explain"
    plumbing = lines.index("# The flags of Args, their checks and the resume rules; the algorithm is all above.")
    main = next(i for i, line in enumerate(lines) if line.startswith("def main("))
    assert main < plumbing < next(i for i, line in enumerate(lines) if line.startswith("def validate("))
    assert not re.search(r"(?<![\w.])a\.[a-z_]+", "\n".join(line.split("#")[0] for line in lines)), "`args`, not `a`"


def _docstring_items(src):
    """The numbered details and the dash-led deviations of a module docstring, as lists of lines."""
    doc = ast.get_docstring(ast.parse(src))
    details = re.findall(r"^ ?(\d+)\. (.+)$", doc, re.M)
    deviations = re.findall(r"^ - (.+)$", doc, re.M)
    continuation = re.findall(r"^ {3,}\S", doc, re.M)  # an item that runs on to a second line
    return details, deviations, continuation


@pytest.mark.parametrize("script", sorted(LIMITS))
def test_docstring_details_and_deviations_are_one_line_each_and_numbered_as_on_the_page(script):
    details, deviations, continuation = _docstring_items(_read(script))
    assert details and deviations and not continuation
    assert [int(n) for n, _ in details] == list(range(1, len(details) + 1))
    page = _read(f"docs/{script[:-3]}.md")
    section = page.split("## Implementation details", 1)[1].split("\n## ", 1)[0]
    assert re.findall(r"^(\d+)\. ", section, re.M) == [n for n, _ in details]  # the page's list, the same numbers
    section = page.split("## Deviations", 1)[1].split("\n## ", 1)[0]
    assert len(re.findall(r"^- ", section, re.M)) == len(deviations)  # one bullet per docstring deviation


def _slug(heading):
    heading = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return heading.replace(" ", "-")


MARKDOWN = sorted(["README.md", *glob.glob("docs/*.md", root_dir=ROOT), *glob.glob("research/*.md", root_dir=ROOT),
                   "benchmarks/README.md", "checkpoints/README.md"])


@pytest.mark.parametrize("page", MARKDOWN)
def test_every_link_of_a_page_reaches_a_file_and_heading(page):
    text = _read(page)
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if target.startswith(("http://", "https://")):
            continue
        path, _, anchor = target.partition("#")
        full = os.path.normpath(os.path.join(ROOT, os.path.dirname(page), path)) if path else os.path.join(ROOT, page)
        assert os.path.exists(full), f"{page}: {target}"
        if anchor and full.endswith(".md"):
            slugs = {_slug(h) for h in re.findall(r"^#+ (.+)$", open(full).read(), re.M)}
            assert anchor in slugs, f"{page}: {target}"


@pytest.mark.parametrize("folder", ["docs", "research"])
def test_every_committed_figure_table_and_output_is_cited_by_a_page(folder):
    cited = "\n".join(_read(p) for p in MARKDOWN)
    for path in glob.glob(f"{folder}/*/*", root_dir=ROOT) + glob.glob(f"{folder}/*/*/*", root_dir=ROOT):
        if os.path.isfile(os.path.join(ROOT, path)):
            assert os.path.basename(path) in cited, f"{path} is cited by no page"


def test_pages_are_read_in_one_sitting_and_the_front_page_is_short():
    for page in PAGES:
        assert len(_read(page).split()) <= 3000, page
    readme = _read("README.md")
    assert len(readme.encode()) <= 10 * 1024
    for row in re.findall(r"^\|(.+)\|$", readme, re.M):
        for cell in row.split(" | "):
            assert len(cell.split()) <= 40, cell[:80]
    assert not re.search(r"\b[Ll]ines? \d+", "\n".join(_read(p) for p in PAGES))  # name functions, not lines


def test_benchmarks_hold_only_what_pages_cite_and_research_lists_its_studies():
    cited, index = "\n".join(_read(p) for p in PAGES + ["docs/envs.md", "README.md"]), _read("benchmarks/README.md")
    for script in glob.glob("benchmarks/*.py", root_dir=ROOT):
        assert os.path.basename(script) in cited, f"{script}: no page uses it (research/ holds the studies)"
        assert f"| `{os.path.basename(script)}` |" in index, f"{script}: not in benchmarks/README.md's table"
    index = _read("research/README.md")
    for page in glob.glob("research/*.md", root_dir=ROOT):
        assert page.endswith("README.md") or os.path.basename(page) in index
    for script in glob.glob("research/*.py", root_dir=ROOT):
        assert os.path.basename(script) in index, script


@pytest.mark.parametrize("page", ["docs/dreamer.md", "docs/trajectory_transformer.md", "docs/splt.md"])
def test_the_reading_order_a_page_promises_is_the_scripts(page):
    paragraph = _read(page).split("The file reads top to bottom:", 1)[1].split("\n\n", 1)[0]
    lines = _read(os.path.basename(page)[:-3] + ".py").splitlines()
    defined = {m.group(1): i for i, line in enumerate(lines) if (m := re.match(r"(?:def|class) (\w+)", line))}
    named = re.findall(r"`(\w+)`", paragraph)
    assert len(named) >= 6 and all(name in defined for name in named), named
    assert [defined[name] for name in named] == sorted(defined[name] for name in named), named


@pytest.mark.parametrize("page", PAGES)
def test_an_algorithm_page_has_the_sections_of_every_page_in_order(page):
    sections = re.findall(r"^## (.+)$", _read(page), re.M)
    wanted = ["Overview", "Usage", "Paper to code", "Implementation details",
              "Deviations from the paper and the reference code", "Logged metrics", "Healthy run", "Results", "Speed"]
    assert [s for s in sections if s in wanted] == wanted, sections


def test_the_front_pages_results_are_the_pages_results():
    rows = [line for line in _read("README.md").splitlines() if re.match(r"\| \[`\w+\.py`\]", line)]
    assert len(rows) == 4
    for line in rows:
        script = re.match(r"\| \[`(\w+)\.py`\]", line).group(1)
        results = _read(f"docs/{script}.md").split("\n## Results", 1)[1].split("\n## Speed", 1)[0]
        measured = [float(x) for x in re.findall(r"-?\d+\.\d+", results)]
        for number in re.findall(r"(?<![\w.])-?\d+\.\d+", line.split(" | ")[3]):  # the headline result's cell
            places = len(number.split(".")[1])
            assert any(round(y, places) == float(number) for y in measured), f"README, {script}.py: {number}"


def test_envs_stays_small_and_holds_no_learning_code():
    src = _read("envs.py")
    assert len(src.splitlines()) < 500 and max(len(line) for line in src.splitlines()) <= 120
    assert not re.search(r"^\s*(import|from) torch", src, re.M)
