"""The installed packages live under one `propvent.` namespace (issue 18): the folders core, chain,
plant_sim, monitor and training stay where they are and pyproject.toml maps them to propvent.core, ...
This rewrites the import lines, and the dotted module names in strings and docs (`python -m
training.broad`, "monitor.live:main", a logger's name), of the tracked files (reports/ excepted: they
are generated records) to those names. Idempotent: re-run it after merging a branch written against the
folders' bare names, or before issue 18 moved the detection chain to chain/ (monitor.pipeline ->
propvent.chain.pipeline, core.drive -> propvent.chain.drive, ...); tests/test_layout.py fails until it is.

    python3 .ci/namespace_imports.py [--imports-only] [FILE...]

Then, between the mapped folders, the imports become relative (step 2 below: `from ..core import wire`).

--imports-only: the import lines alone (for a file someone else is editing; its prose can follow later)."""
import os, re, subprocess, sys
PKGS = ("core", "chain", "plant_sim", "monitor", "training")
P = "|".join(PKGS)
root = subprocess.run(["git", "rev-parse", "--show-toplevel"], capture_output=True, text=True).stdout.strip()
# the modules (and subpackages) of each folder: a dotted name is rewritten only if it names one of them
mods = {p: sorted({f[:-3] for f in os.listdir(os.path.join(root, p)) if f.endswith(".py") and f != "__init__.py"}
                  | {d for d in os.listdir(os.path.join(root, p)) if os.path.isfile(os.path.join(root, p, d, "__init__.py"))},
                  key=len, reverse=True) for p in PKGS}
mods["core"] += ["configs", "models", "__version__"]
DOTTED = re.compile(r"(?<![\w./-])(" + P + r")\.(" + "|".join(sorted({m for v in mods.values() for m in v}, key=len, reverse=True)) + r")\b")
FROM = re.compile(r"^(\s*)from (" + P + r")(\.[\w.]+)? import ")
IMPORT = re.compile(r"^(\s*)import (" + P + r")(\.[\w.]+)?(\s|,|$)")


def dotted(m):
    pkg, mod = m.group(1), m.group(2)
    return f"propvent.{pkg}.{mod}" if mod in mods[pkg] else m.group(0)


# issue 18's moves (chain/ and propvent/bench_classifier.py), for a branch written before them: a bare or
# namespaced old name is first re-pointed to the module's new folder
MOVED_CHAIN = "stages|pipeline_settings|pipeline|features|classifier|model_file|strategy|observer|detector"
MOVES = [(rf"(?<![\w./-])((?:propvent\.)?)monitor\.({MOVED_CHAIN})\b", r"\1chain.\2"),
         (rf"^(\s*)from ((?:propvent\.)?)monitor import ({MOVED_CHAIN})\b", r"\1from \2chain import \3"),
         (r"(?<![\w./-])((?:propvent\.)?)core\.(debounce|drive)\b", r"\1chain.\2"),
         (r"^(\s*)from ((?:propvent\.)?)core import drive$", r"\1from \2chain import drive"),
         (r"(?<![\w./-])(?:propvent\.)?monitor\.bench_classifier\b", "propvent.bench_classifier")]
MOVED_PATHS = [(rf"\bmonitor/({MOVED_CHAIN})\.py\b", r"chain/\1.py"), (r"\bcore/(debounce|drive)\.py\b", r"chain/\1.py"),
               (r"\bmonitor/bench_classifier\.py\b", "propvent/bench_classifier.py")]


def line_fix(line, imports_only):
    is_import = re.match(r"^\s*(from|import) ", line)
    if is_import or not imports_only:
        for a, b in MOVES + ([] if is_import else MOVED_PATHS):
            line = re.sub(a, b, line)
    if FROM.match(line):
        return FROM.sub(lambda m: f"{m.group(1)}from propvent.{m.group(2)}{m.group(3) or ''} import ", line)
    if re.match(r"^\s*import ", line) and not line.strip().startswith("import propvent"):
        head, _, rest = line.partition("import ")
        code, hash_, comment = rest.partition("#")
        names = [n.strip() for n in code.split(",")]
        if any(re.match(r"(" + P + r")(\.|$|\s)", n) for n in names):
            if any(re.match(r"(" + P + r")$", n) for n in names):        # `import core`: bind the old name
                names = [f"propvent.{n} as {n}" if re.match(r"(" + P + r")$", n) else n for n in names]
            names = [f"propvent.{n}" if re.match(r"(" + P + r")\.", n) else n for n in names]
            return head + "import " + ", ".join(names) + ("  " + hash_ + comment if hash_ else "")
        return line
    if imports_only:
        return line
    return DOTTED.sub(dotted, line)


def main(argv):
    imports_only = "--imports-only" in argv
    files = [a for a in argv if a != "--imports-only"] or subprocess.run(
        ["git", "ls-files"], capture_output=True, text=True, cwd=root).stdout.split()
    for f in files:
        if f.startswith("reports/") or f == ".ci/namespace_imports.py" or not re.search(r"(\.py|\.md|\.toml|\.json5|Makefile|\.cfg|/run)$", f):
            continue
        path = os.path.join(root, f)
        try:
            s = open(path).read()
        except (UnicodeDecodeError, FileNotFoundError, IsADirectoryError):
            continue
        t = "\n".join(line_fix(line, imports_only or not f.endswith((".py", ".md", "Makefile", ".toml")))
                      for line in s.split("\n"))
        if t != s:
            open(path, "w").write(t)
            print(f)




# --- step 2: relative imports between the mapped folders ---------------------------------------------
# A file of a mapped folder (core/wire.py = propvent.core.wire) imports another mapped folder's module
# relatively (`from ..core import wire`): the same module when installed, and a path in the checkout
# (the root's __init__.py makes the checkout one package), so tools that read the checkout by its files
# see which folder imports which. The applications (propvent/) keep absolute names: the installed
# package `propvent` is their own folder, whose parent is no package.
MAPPED = ("core", "chain", "plant_sim", "monitor", "training")
REL_FROM = re.compile(r"^(\s*)from propvent\.(" + "|".join(MAPPED) + r")((?:\.\w+)*) import (.*)$")
REL_IMPORT_AS = re.compile(r"^(\s*)import propvent\.(" + "|".join(MAPPED) + r")((?:\.\w+)*)\.(\w+) as (\w+)(\s*#.*)?$")


def relative_line(line, here):
    m = REL_FROM.match(line)
    if m:
        indent, pkg, rest, names = m.groups()
        base = "." if pkg == here else ".." + pkg
        mod = (base + rest) if pkg != here else ("." + rest[1:] if rest else ".")
        return f"{indent}from {mod} import {names}"
    m = REL_IMPORT_AS.match(line)
    if m:
        indent, pkg, rest, mod, alias, comment = m.groups()
        base = ("." + rest[1:] if rest else ".") if pkg == here else ".." + pkg + rest
        return f"{indent}from {base} import {mod}{'' if mod == alias else ' as ' + alias}{comment or ''}"
    return line


def relative(files=None):
    files = files or subprocess.run(["git", "ls-files", *MAPPED], capture_output=True, text=True, cwd=root).stdout.split()
    for f in files:
        here = f.split("/")[0]
        if not f.endswith(".py") or here not in MAPPED:
            continue
        path = os.path.join(root, f)
        s = open(path).read()
        t = "\n".join(relative_line(line, here) for line in s.split("\n"))
        if t != s:
            open(path, "w").write(t)
            print(f)


if __name__ == "__main__":
    main(sys.argv[1:])
    relative([a for a in sys.argv[1:] if a != "--imports-only"])
