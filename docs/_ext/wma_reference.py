"""The reference pages' generated parts, read from the code at build time so they cannot drift from it.

Directives (used inside a MyST page's ```` ```{eval-rst} ```` block, since they emit reStructuredText):

- ``wma-cli``: `wmaudit` and every command and subcommand of it, from the parser it runs (`cli.app.build_parser`);
- ``wma-pytest-options``: every option and ini name the pytest plugin registers (`pytest_plugin.options`), with
  the default each resolves to (`worldmodel_audit.core.defaults`);
- ``wma-pytest-fixtures``: the fixtures `pytest_plugin.fixtures` defines, with their docstrings;
- ``wma-defaults``: every constant of `worldmodel_audit.core.defaults`, with its source comments;
- ``wma-schema MODULE:NAME``: a JSON Schema of the library as a field table, and the schema itself;
- ``wma-facade``: every name of the public facade (`worldmodel_audit._EXPORTS`), documented by autodoc.
"""

from __future__ import annotations

import argparse
import ast
import importlib
import inspect
import json
import os
import re
from collections.abc import Iterator
from pathlib import Path
from typing import Any, ClassVar

from docutils.parsers.rst import directives
from docutils.statemachine import StringList
from sphinx.application import Sphinx
from sphinx.util.docutils import SphinxDirective

REPO = Path(__file__).resolve().parents[2]
DEFAULTS = REPO / "src" / "worldmodel_audit" / "core" / "defaults.py"
FIXTURES = REPO / "pytest_plugin" / "fixtures.py"
DEFAULTS_MODULE = "worldmodel_audit.core.defaults"


INLINE = re.compile(r"(``.+?``|`[^`]+`)")
ITEM = re.compile(r"^(\s*)([-*•]|\d+[.)])\s+")


def rst_text(text: str) -> str:
    """Plain prose (a comment, a help text, a docstring paragraph) as one line of reST: `code` spans become
    literals, markup characters are escaped."""
    out = []
    for part in INLINE.split(" ".join(text.split())):
        if part.startswith("``") and part.endswith("``") and len(part) > 4:
            out.append(f"\\ {part}\\ ")
        elif part.startswith("`") and part.endswith("`") and len(part) > 2:
            out.append(f"\\ ``{part[1:-1]}``\\ ")
        else:
            out.append(re.sub(r"([\\*|_`<>\[\]])", r"\\\1", part))
    line = "".join(out).strip()
    line = line[2:] if line.startswith("\\ ") else line
    return line[:-2] if line.endswith("\\ ") else line.rstrip("\\")


def plain_to_rst(lines: list[str]) -> list[str]:
    """A docstring written as plain text (the project's style: `code` in single backticks) as reST: paragraphs
    and list items each made one escaped line, literal blocks after `::` kept as they are."""
    out: list[str] = []
    item: list[str] = []
    prefix, literal_from = "", None

    def flush() -> None:
        if item:
            out.append(prefix + rst_text(" ".join(item)))
            item.clear()

    for line in lines:
        depth = len(line) - len(line.lstrip())
        if literal_from is not None and (not line.strip() or depth > literal_from):
            out.append(line)
            continue
        literal_from = None
        if not line.strip():
            flush()
            out.append("")
            continue
        bullet = ITEM.match(line)
        if bullet or not item:
            flush()
            prefix = bullet.group(0) if bullet else " " * depth
            line = line[bullet.end():] if bullet else line.strip()
        item.append(line.strip())
        if line.rstrip().endswith("::"):
            flush()
            literal_from = depth
    flush()
    return out


def indent(lines: list[str], by: int = 3) -> list[str]:
    return [" " * by + line if line else "" for line in lines]


class Generated(SphinxDirective):
    """A directive whose body is reST generated from the code, parsed in place."""

    def lines(self) -> list[str]:
        raise NotImplementedError

    def run(self) -> list[Any]:
        from docutils import nodes

        container = nodes.container()
        source = self.get_source_info()[0]
        text = StringList(self.lines(), source=source)
        self.state.nested_parse(text, self.content_offset, container, match_titles=True)
        return container.children


# --- the command line --------------------------------------------------------------------------------------------


def subcommands(parser: argparse.ArgumentParser) -> list[tuple[str, str, argparse.ArgumentParser]]:
    """(name, the help `wmaudit --help` lists it with, its parser) of each subcommand of `parser`, in order."""
    out = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help or "" for a in action._choices_actions}
            out += [(name, helps.get(name, ""), sub) for name, sub in action.choices.items()]
    return out


def command_paths(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """Every command path of `parser`: () for `wmaudit` itself, then each subcommand's, nested ones too."""
    return [path, *(p for name, _, sub in subcommands(parser) for p in command_paths(sub, (*path, name)))]


def _invocation(formatter: argparse.HelpFormatter, action: argparse.Action) -> str:
    if not action.option_strings:
        return action.metavar if isinstance(action.metavar, str) else action.dest
    return formatter._format_action_invocation(action)


def _said_default(action: argparse.Action, text: str) -> str:
    """' (default: ``X``)' where the help does not give the default itself and there is one to give."""
    default = action.default
    if action.nargs == 0 or default in (None, argparse.SUPPRESS, [], (), "") or "default" in text.lower():
        return ""
    shown_value = " ".join(map(str, default)) if isinstance(default, list | tuple) else str(default)
    return f" (default: ``{shown_value}``)"


def action_lines(formatter: argparse.HelpFormatter, action: argparse.Action) -> list[str]:
    """One argument as an `option` directive: its invocation, help, choices (unless the invocation lists them)
    and default (unless the help says it)."""
    text = formatter._expand_help(action) if action.help else ""
    invocation = _invocation(formatter, action)
    body = (rst_text(text) if text else "") + _said_default(action, text)
    if action.choices and "{" not in invocation and not isinstance(action, argparse._SubParsersAction):
        body += "; one of " + ", ".join(f"``{c}``" for c in action.choices)
    return [f".. option:: {invocation}", "", f"   {body.strip()}", ""]


def command_lines(path: tuple[str, ...], summary: str, parser: argparse.ArgumentParser, level: int) -> list[str]:
    """A command's section: title, what it does, usage, its arguments group by group, then its subcommands."""
    program = " ".join(("wmaudit", *path))
    formatter = parser._get_formatter()
    underline = "=-~^"[min(level, 3)]
    out = [f"``{program}``", underline * (len(program) + 4), ""]
    for text in (summary, parser.description if parser.description != summary else None):
        if text:
            out += [rst_text(text), ""]
    out += [".. code-block:: text", "", *indent(parser.format_usage().rstrip().splitlines()), "",
            f".. program:: {program}", ""]
    for group in parser._action_groups:
        actions = [a for a in group._group_actions if a.help is not argparse.SUPPRESS and
                   not isinstance(a, argparse._SubParsersAction | argparse._HelpAction)]
        if actions:
            out += [f".. rubric:: {group.title}", ""]
            for action in actions:
                out += action_lines(formatter, action)
    for name, help_text, sub in subcommands(parser):
        out += command_lines((*path, name), help_text, sub, level + 1)
    return out


class Cli(Generated):
    """`wmaudit` and every command and subcommand of it, read from the parser `wmaudit` runs."""

    def lines(self) -> list[str]:
        from worldmodel_audit.cli.app import build_parser

        previous = os.environ.get("COLUMNS")
        os.environ["COLUMNS"] = "100"  # the usage lines, wrapped as tests/test_cli_help.py's goldens are
        try:
            parser = build_parser()
            out = command_lines((), "", parser, 0)[3:]  # the page's own title stands for `wmaudit`'s
        finally:
            if previous is None:
                del os.environ["COLUMNS"]
            else:
                os.environ["COLUMNS"] = previous
        return out


# --- the pytest plugin -------------------------------------------------------------------------------------------


class _Recorder:
    """Stands in for pytest's Parser and OptionGroup: records what the plugin registers."""

    def __init__(self) -> None:
        self.ini: list[tuple[str, str, dict[str, Any]]] = []
        self.options: list[tuple[str, dict[str, Any]]] = []

    def addini(self, name: str, help: str, **kwargs: Any) -> None:
        self.ini.append((name, help, kwargs))

    def getgroup(self, *args: Any) -> _Recorder:
        return self

    def addoption(self, flag: str, **kwargs: Any) -> None:
        self.options.append((flag, kwargs))


def plugin_registrations() -> _Recorder:
    """What `pytest_plugin.options` registers with pytest: its ini names and its command-line options."""
    from pytest_plugin import options

    recorder = _Recorder()
    options.add_ini(recorder)
    options.add_command_line(recorder)
    return recorder


def default_of(name: str) -> str:
    """`NAME` of `core.defaults` as a cross-reference, and its value."""
    value = getattr(importlib.import_module(DEFAULTS_MODULE), name)
    return f":py:data:`~{DEFAULTS_MODULE}.{name}` (``{shown(value)}``)"


def shown(value: Any) -> str:
    """A default's value as a reader writes it."""
    if isinstance(value, Path):
        return str(value)
    return repr(value)


def type_name(value: Any, annotation: str | None) -> str:
    """A default's type as its source annotates it, else its value's type (`pathlib.Path` for a path)."""
    if annotation:
        return annotation
    return "~pathlib.Path" if isinstance(value, Path) else type(value).__name__


def _strip_default(help_text: str) -> str:
    return re.sub(r" \(default: worldmodel_audit\.core\.defaults\.[A-Z_]+\)$", "", help_text)


class PytestOptions(Generated):
    """Every command-line option and ini name of the plugin."""

    def lines(self) -> list[str]:
        from pytest_plugin import options

        rec = plugin_registrations()
        by_flag = {flag: (ini, default) for flag, ini, default, _ in options.OPTIONS}
        out = [".. program:: pytest", ""]
        for flag, kw in rec.options:
            value = "" if kw.get("action") == "store_true" else f" <{kw.get('metavar') or 'value'}>"
            out += [f".. option:: {flag}{value}", ""]
            body = [rst_text(_strip_default(kw.get("help", ""))), ""]
            if flag in by_flag:
                ini, default = by_flag[flag]
                body += [f"ini: :confval:`{ini}`" + (f" · default: {default_of(default)}" if default else ""), ""]
            elif kw.get("action") == "append":
                body += ["repeatable; ini: :confval:`world_model_args` (one ``KEY=VALUE`` a line)", ""]
            else:
                body += ["command line only", ""]
            out += indent(body)
        out += [".. rubric:: ini settings", "",
                "The same settings in ``[tool.pytest.ini_options]`` of ``pyproject.toml`` (or ``pytest.ini``, "
                "``tox.ini``, ``setup.cfg``); a command-line value wins over the ini value.", ""]
        flag_of = {ini: flag for flag, (ini, _) in by_flag.items()}
        for name, help_text, kw in rec.ini:
            out += [f".. confval:: {name}", f"   :type: ``{kw.get('type') or 'string'}``", ""]
            same = flag_of.get(name, "--world-model-arg" if name == "world_model_args" else None)
            body = [rst_text(_strip_default(help_text)), ""]
            if same:
                body += [f"command line: :option:`pytest {same}`", ""]
            out += indent(body)
        return out


def _fixture_functions(path: Path) -> Iterator[tuple[str, str, str]]:
    """(name, scope, docstring) of each `@pytest.fixture` function in `path`."""
    tree = ast.parse(path.read_text())
    for node in tree.body:
        if not isinstance(node, ast.FunctionDef):
            continue
        for deco in node.decorator_list:
            call = deco if isinstance(deco, ast.Call) else None
            target = call.func if call else deco
            if ast.unparse(target) in ("pytest.fixture", "fixture"):
                scope = next((ast.literal_eval(k.value) for k in (call.keywords if call else ())
                              if k.arg == "scope"), "function")
                yield node.name, scope, ast.get_docstring(node) or ""


class PytestFixtures(Generated):
    """The fixtures a custom suite can use."""

    def lines(self) -> list[str]:
        out = []
        for name, scope, doc in _fixture_functions(FIXTURES):
            out += [f".. py:function:: {name}()", "   :no-index:", "", f"   *{scope}-scoped fixture.*", "",
                    f"   {rst_text(doc)}", ""]
        return out


# --- defaults ----------------------------------------------------------------------------------------------------


def _comment_lines(source: list[str], lineno: int) -> list[str]:
    """The block of `#` comment lines right above line `lineno` (1-based)."""
    out: list[str] = []
    i = lineno - 2
    while i >= 0 and source[i].lstrip().startswith("#"):
        out.insert(0, source[i].strip().lstrip("#").strip())
        i -= 1
    return out


def _trailing_comment(line: str) -> str:
    """The comment after the code on `line` (no `#` inside strings in defaults.py)."""
    match = re.search(r"\s#\s?(.*)$", line)
    return match.group(1) if match else ""


def defaults_entries() -> list[tuple[list[str], str, str, str, str | None]]:
    """(comment block above it, name, source expression, trailing comment, annotation) of every constant of
    `core.defaults`."""
    text = DEFAULTS.read_text()
    source = text.splitlines()
    entries = []
    for node in ast.parse(text).body:
        target = node.targets[0] if isinstance(node, ast.Assign) else getattr(node, "target", None)
        if not isinstance(target, ast.Name) or not target.id.isupper() or node.value is None:
            continue
        end = source[node.end_lineno - 1]
        kind = ast.unparse(node.annotation) if isinstance(node, ast.AnnAssign) else None
        entries.append((_comment_lines(source, node.lineno), target.id, ast.unparse(node.value),
                        _trailing_comment(end), kind))
    return entries


def default_users() -> dict[str, list[str]]:
    """NAME -> the pytest options whose default it is."""
    from pytest_plugin import options

    users: dict[str, list[str]] = {}
    for flag, _, name, _ in options.OPTIONS:
        if name:
            users.setdefault(name, []).append(flag)
    return users


class Defaults(Generated):
    """Every constant of `core.defaults`, grouped under the comments that introduce them."""

    def lines(self) -> list[str]:
        module = importlib.import_module(DEFAULTS_MODULE)
        users = default_users()
        out = [f".. py:module:: {DEFAULTS_MODULE}", ""]
        for above, name, expr, note, kind in defaults_entries():
            if above:
                out += [rst_text(" ".join(above)), ""]
            value = getattr(module, name)
            out += [f".. py:data:: {name}", f"   :value: {shown(value)}", f"   :type: {type_name(value, kind)}", ""]
            body = []
            if note:
                body += [rst_text(note), ""]
            if expr != repr(value) and not isinstance(value, Path):
                body += [f"Defined as ``{expr}``.", ""]
            if name in users:
                body += ["The default of " + ", ".join(f":option:`pytest {f}`" for f in users[name]) + ".", ""]
            out += indent(body)
        functions = [(n, f) for n, f in vars(module).items()
                     if inspect.isfunction(f) and f.__module__ == DEFAULTS_MODULE]
        if functions:
            out += [".. rubric:: Functions", ""]
            for fname, _ in functions:
                out += [f".. autofunction:: {DEFAULTS_MODULE}.{fname}", ""]
        return out


# --- JSON Schemas ------------------------------------------------------------------------------------------------


def _type_of(schema: dict[str, Any]) -> str:
    if "enum" in schema:
        return "one of " + ", ".join(f"``{json.dumps(v)}``" for v in schema["enum"])
    kind = schema.get("type", "any")
    kinds = kind if isinstance(kind, list) else [kind]
    return " or ".join(kinds)


def _constraints(schema: dict[str, Any]) -> str:
    parts = []
    for key, label in (("minimum", "≥"), ("maximum", "≤"), ("minLength", "length ≥"), ("minItems", "items ≥"),
                       ("minProperties", "entries ≥")):
        if key in schema:
            parts.append(f"{label} {schema[key]}")
    if "pattern" in schema:
        parts.append(f"matches ``{schema['pattern']}``")
    names = schema.get("propertyNames")
    if names:
        parts.append("keys " + _constraints(names) if "enum" not in names else
                     "keys " + _type_of(names))
    return ", ".join(parts)


Row = tuple[str, str, bool, str, str]  # field path, type, required, constraints, description


def _row(here: str, sub: dict[str, Any], required: bool) -> Row:
    return here, _type_of(sub), required, _constraints(sub), sub.get("description", "")


def schema_rows(schema: dict[str, Any], path: str = "") -> Iterator[Row]:
    """Every field of `schema`, nested ones with dotted paths: `[]` for an array's items, `<key>` for an object's
    free-named entries."""
    required = set(schema.get("required", ()))
    for name, sub in schema.get("properties", {}).items():
        here = f"{path}.{name}" if path else name
        yield _row(here, sub, name in required)
        yield from _children(sub, here)
    extra = schema.get("additionalProperties")
    if isinstance(extra, dict) and not schema.get("properties"):
        here = f"{path}.<key>" if path else "<key>"
        yield _row(here, extra, False)
        yield from _children(extra, here)


def _children(sub: dict[str, Any], here: str) -> Iterator[Row]:
    if isinstance(sub.get("items"), dict):
        items = sub["items"]
        if "properties" in items or "additionalProperties" in items or "items" in items:
            yield _row(f"{here}[]", items, False)
            yield from _children(items, f"{here}[]")
    if "properties" in sub or isinstance(sub.get("additionalProperties"), dict):
        yield from schema_rows(sub, here)


def load_schema(target: str) -> tuple[dict[str, Any], str]:
    """`module:NAME` -> (the schema object, its qualified name)."""
    module_name, _, name = target.partition(":")
    return getattr(importlib.import_module(module_name), name), f"{module_name}.{name}"


class Schema(Generated):
    """One JSON Schema of the library: its fields as a table, then the schema as the library checks it."""

    required_arguments = 1
    option_spec: ClassVar[dict[str, Any]] = {"intro": directives.unchanged}

    def lines(self) -> list[str]:
        schema, qualified = load_schema(self.arguments[0])
        rows = list(schema_rows(schema))
        described = any(row[4] for row in rows)
        widths = "26 18 8 20 28" if described else "30 30 10 30"
        out = [self.options.get("intro", f"Checked against ``{qualified}`` when it is read."), "",
               ".. list-table::", "   :header-rows: 1", f"   :widths: {widths}", "",
               "   * - field", "     - type", "     - required", "     - constraints"]
        out += ["     - meaning"] if described else []
        for field, kind, required, constraints, description in rows:
            out += [f"   * - ``{field}``", f"     - {kind}", f"     - {'yes' if required else ''}",
                    f"     - {constraints}"]
            out += [f"     - {rst_text(description)}"] if described else []
        out += ["", ".. code-block:: json", "   :caption: the JSON Schema", "",
                *indent(json.dumps(schema, indent=2, ensure_ascii=False).splitlines()), ""]
        return out


# --- the facade --------------------------------------------------------------------------------------------------


# The facade's names grouped by the stage that defines them, in this order, under these headings.
STAGES = {"api": "Audit, attack and score a live model", "starter": "Starter suite",
          "dataset": "Audit sets", "models": "Models and scoring", "evaluation": "The audit, its metrics and gates",
          "search": "Searching for false successes", "store": "Counterexamples", "planning": "Planners and the attack",
          "engine": "The data engine", "tasks": "Tasks", "interventions": "Intervention operators",
          "core": "Errors"}


def stage_of(module: str) -> str:
    return module.split(".")[1]


def facade() -> list[tuple[str, str, str | None]]:
    """(public name, defining module, attribute or None for a re-exported module) of the facade, in table order."""
    import worldmodel_audit as wma

    return [(name, module, attribute) for name, (module, attribute) in wma._EXPORTS.items()]


def module_members(module: Any) -> dict[str, Any]:
    """The names autodoc documents of `module`: its `__all__`, else its public names defined in it."""
    names = getattr(module, "__all__", None) or [
        n for n, v in vars(module).items()
        if not n.startswith("_") and getattr(v, "__module__", None) == module.__name__]
    return {n: getattr(module, n) for n in names}


class Facade(Generated):
    """Every facade name: `wma.NAME`, documented by autodoc from its defining module. A module re-exported as a
    namespace lists its members, less those documented under a facade name of their own or an earlier module."""

    def lines(self) -> list[str]:
        import worldmodel_audit as wma

        order = {stage: i for i, stage in enumerate(STAGES)}
        entries = sorted(facade(), key=lambda e: order.get(stage_of(e[1]), len(order)))
        shown_ids = {id(getattr(wma, name)): name for name, _, attribute in entries if attribute is not None}
        out, heading = [], None
        for name, module, attribute in entries:
            stage = stage_of(module)
            if stage != heading:
                heading = stage
                title = STAGES.get(stage, stage)
                out += [title, "=" * len(title), ""]
            out += [f"``wma.{name}``", "-" * (len(name) + 8), ""]
            if attribute is None:
                out += self.module_lines(name, module, shown_ids)
                continue
            obj = getattr(wma, name)
            where = f"``{module}.{attribute}``"
            out += [f"Defined as {where}." if attribute == name else
                    f"Defined as {where}, exported as ``wma.{name}``.", ""]
            if inspect.isclass(obj):
                kind = "autoexception" if issubclass(obj, BaseException) else "autoclass"
                out += [f".. {kind}:: {module}.{attribute}", "   :members:", ""]
            elif callable(obj):
                out += [f".. autofunction:: {module}.{attribute}", ""]
            else:
                out += [f".. autodata:: {module}.{attribute}", "   :no-value:", ""]
        return out

    @staticmethod
    def module_lines(name: str, module: str, shown_ids: dict[int, str]) -> list[str]:
        """A re-exported module: its docstring and members, less what another entry documents (named instead)."""
        members = module_members(importlib.import_module(module))
        elsewhere = {n: shown_ids[id(v)] for n, v in members.items() if id(v) in shown_ids}
        out = [f"The module ``{module}``, re-exported as ``wma.{name}``.", "",
               f".. automodule:: {module}", "   :members:"]
        if elsewhere:
            out.append("   :exclude-members: " + ", ".join(sorted(elsewhere)))
        out.append("")
        if elsewhere:
            out += ["Also in it: " + ", ".join(f"``{n}`` (``wma.{where}``)" for n, where in sorted(elsewhere.items()))
                    + ".", ""]
        for n, v in members.items():
            shown_ids.setdefault(id(v), f"{name}.{n}")
        return out


# --- wiring ------------------------------------------------------------------------------------------------------

GENERATED_PAGES = ("reference/",)  # re-read on every build: what they show comes from the code, not the page


def plain_docstrings(app: Sphinx, what: str, name: str, obj: Any, options: Any, lines: list[str]) -> None:
    """autodoc: the library's docstrings are plain text with `code` spans; make them reST."""
    lines[:] = plain_to_rst(lines)


def always_reread(app: Sphinx, env: Any, added: set[str], changed: set[str], removed: set[str]) -> list[str]:
    return [doc for doc in env.found_docs if doc.startswith(GENERATED_PAGES) and doc not in added | changed]


def annotation_as_text(app: Sphinx, env: Any, node: Any, contnode: Any) -> Any:
    """On the generated pages, a type in an annotation or signature that no page documents (numpy's, torch's, the
    standard library's, an internal class) is shown as text: with no intersphinx (offline) it cannot be linked.
    Every other unresolved reference stays an error under `-n`."""
    if node.get("refdomain") == "py" and node.get("refdoc", "").startswith(GENERATED_PAGES) and \
            node.get("reftype") in ("class", "obj"):
        return contnode
    return None


def setup(app: Sphinx) -> dict[str, Any]:
    app.add_directive("wma-cli", Cli)
    app.add_directive("wma-pytest-options", PytestOptions)
    app.add_directive("wma-pytest-fixtures", PytestFixtures)
    app.add_directive("wma-defaults", Defaults)
    app.add_directive("wma-schema", Schema)
    app.add_directive("wma-facade", Facade)
    app.connect("autodoc-process-docstring", plain_docstrings)
    app.connect("env-get-outdated", always_reread)
    app.connect("missing-reference", annotation_as_text)
    return {"parallel_read_safe": True, "parallel_write_safe": True}
