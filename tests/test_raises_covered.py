"""Every ``raise`` in the package has a test that checks its message.

The check reads ``syndist/**/*.py`` and ``tests/**/*.py`` with ``ast`` (it imports neither) and takes a second
or two. The book's check cells do not count: ``tests/`` is what CI runs.

**A raise** is ``raise SomeError(message, ...)``. Its message is a *template*: the literal text of the string
or the f-string's constant parts, with a *hole* wherever a value is formatted in (``f"{path}: no such folder"``
is a hole, then ``: no such folder``); a module constant or a local string variable formatted in is read as
its text, and a conditional (``'JSON' if ... else 'YAML'``) gives one template per branch.
``raise self._helper(...)`` reads the ``return SomeError(...)`` lines of the helper. A raise with no text of
its own is *forwarded* and not checked: a bare ``raise``, an exception object raised again,
``raise ValueError(str(error))``, a caught error's message behind a prefix of fewer than four letters
(``f"{path}: {error}"``); that message is checked where it is first raised.

**A message check** in a test is the pattern of ``pytest.raises(..., match=...)`` or ``excinfo.match(...)``,
the pattern of ``re.search``/``re.match``/``re.fullmatch``, a string on either side of ``in`` or ``==``
(``assert "no such folder" in result.stderr``), or the argument of ``.startswith``/``.endswith``. It becomes
one or more *pieces*: literal text with ``ANY`` for what the test leaves open (a value it formats in that
cannot be read here, ``.*``, ``\\d``, ``[...]``, an unescaped ``.``), one piece per ``|`` alternative. A name
is read as the strings it can hold: what is assigned to it, the ``pytest.mark.parametrize`` values it takes,
the arguments a helper is called with in the same file.

**A piece covers a raise** when it can be read as part of a message the template produces (the raise's own
or one a caller wrapped as ``"...: " + message``), with at least 20 characters of it on the template's
literal text (all of that text when it is shorter; spaces and punctuation count half), and when no other
raise fits the piece better. So ``match=r"speed\\.csv:4: "`` covers nothing (three characters of
punctuation, whatever the error on line 4), ``"use_semantic_head"`` does not cover a long message that has
the word, and ``"is not a number: 'fast'"`` covers the raise whose text that is, not one that merely says
``number``. A piece that fits two raises equally well (two raises with the same words) covers both: the
check cannot tell them apart.

``python tests/test_raises_covered.py`` prints the counts and the raises without a test; ``-v`` also shows
which test covers each raise.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import re
import sys
from collections import Counter, defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "syndist"
TESTS = ROOT / "tests"

NEEDED = 20
"""Characters of a raise's literal text that a test's piece must match (all of it, when it has fewer), spaces
and punctuation counted half (:func:`weight`)."""
GRAM = 5
COMMON = 0.05
"""A piece is scored against a raise when they share a GRAM-character substring that at most a COMMON share of
the raises' texts hold (not ": expected " or ", got "); against every raise whose text has fewer than three
such substrings (the generic messages of syndist.validation, the short ones)."""

ALLOWED: dict[str, str] = {
    # "module: a fragment of the message" -> why no test can raise it. Keep this short: a raise that a
    # test can reach gets a test instead.
}


@dataclasses.dataclass
class Raise:
    where: str  # syndist/deploy.py:293
    source: str  # the raised expression, as written
    templates: list  # the message's templates (one per branch of a conditional): a str per literal character,
    forwarded: bool = False  # None for a hole

    @property
    def text(self) -> str:
        return "".join(t for t in self.templates[0] if t is not None)


# ---------------------------------------------------------------------------------------------- raises


def _templates(node: ast.AST, strings: dict[str, ast.AST] | None = None) -> list[list]:
    """The templates of a str-valued expression, one per branch of its conditionals (at most 8): its literal
    characters, None for each hole (merged)."""
    strings = strings or {}

    def joined(parts: list[list[list]]) -> list[list]:  # every combination of the parts' alternatives
        out = [[]]
        for alternatives in parts:
            out = [a + b for a in out for b in alternatives]
        return out if len(out) <= 8 else [[None]]

    if isinstance(node, ast.Constant) and isinstance(node.value, str):
        found = [list(node.value)]
    elif isinstance(node, ast.JoinedStr):
        parts = []
        for value in node.values:
            inner = value if isinstance(value, ast.Constant) else value.value
            if isinstance(value, ast.Constant):
                parts.append([list(value.value)])
            elif value.conversion == -1 and value.format_spec is None and (
                    isinstance(inner, ast.IfExp) or isinstance(inner, ast.Name) and inner.id in strings):
                parts.append(_templates(inner, strings))  # f"{message}; ..." with message = f"step {n}: ..."
            else:
                parts.append([[None]])
        found = joined(parts)
    elif isinstance(node, ast.BinOp) and isinstance(node.op, ast.Add):
        found = joined([_templates(node.left, strings), _templates(node.right, strings)])
    elif isinstance(node, ast.IfExp):  # "JSON" if ... else "YAML"
        found = _templates(node.body, strings) + _templates(node.orelse, strings)
    elif isinstance(node, ast.Name) and node.id in strings:
        found = _templates(strings[node.id])
    else:  # a value computed at run time: a call, a variable
        found = [[None]]
    merged = []
    for tokens in found:
        merged.append([])
        for token in tokens:
            if not (token is None and merged[-1] and merged[-1][-1] is None):
                merged[-1].append(token)
    return merged


def _template(node: ast.AST, strings: dict[str, ast.AST] | None = None) -> list:
    """The first of :func:`_templates`."""
    return _templates(node, strings)[0]


def _caught_names(node: ast.AST, parents: dict) -> set[str]:
    """Names bound by the ``except ... as name`` handlers around ``node``."""
    names = set()
    while node in parents:
        node = parents[node]
        if isinstance(node, ast.ExceptHandler) and node.name:
            names.add(node.name)
    return names


def _function(node: ast.AST, parents: dict):
    while node in parents:
        node = parents[node]
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            return node
    return None


def _assigned_strings(scope: ast.AST) -> dict[str, ast.AST]:
    """``name = "..."`` / ``name = f"..."`` in a function (the first with literal text wins)."""
    found = {}
    for node in ast.walk(scope):
        if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
            name = node.targets[0].id
            if name not in found and any(t is not None for t in _template(node.value)):
                found[name] = node.value
    return found


def package_raises() -> list[Raise]:
    """Every ``raise SomeError(...)`` of syndist/, with its message's template."""
    found = []
    for path in sorted(PACKAGE.rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        parents = {child: node for node in ast.walk(tree) for child in ast.iter_child_nodes(node)}
        helpers = {node.name: node for node in ast.walk(tree) if isinstance(node, ast.FunctionDef)}
        constants = {t.id: node.value for node in tree.body if isinstance(node, ast.Assign)  # BEGIN = "### ..."
                     and isinstance(node.value, ast.Constant) and isinstance(node.value.value, str)
                     for t in node.targets if isinstance(t, ast.Name)}
        assigned: dict = {}
        for node in ast.walk(tree):
            if not isinstance(node, ast.Raise) or not isinstance(node.exc, ast.Call):
                continue  # a bare raise, or an exception object raised again
            where = f"{path.relative_to(ROOT)}:{node.lineno}"
            call = node.exc
            callee = call.func.attr if isinstance(call.func, ast.Attribute) else getattr(call.func, "id", "")
            if callee[:1].islower() or callee.startswith("_"):  # a helper that builds the exception
                returns = [r.value for r in ast.walk(helpers[callee]) if isinstance(r, ast.Return)] \
                    if callee in helpers else []
                calls = [r for r in returns if isinstance(r, ast.Call) and r.args]
                for made in calls:
                    strings = {**constants, **_assigned_strings(helpers[callee])}
                    found.append(Raise(where, ast.unparse(made), _templates(made.args[0], strings)))
                if not calls:
                    found.append(Raise(where, ast.unparse(call), [[None]], forwarded=True))
                continue
            if not call.args:
                continue  # raise SomeError(): no message
            function = _function(node, parents)
            if function not in assigned:
                assigned[function] = {**constants, **(_assigned_strings(function) if function is not None else {})}
            strings = assigned[function]
            templates = _templates(call.args[0], strings)
            text = "".join(t for t in templates[0] if t is not None)
            caught = _caught_names(node, parents)
            holes_hold_caught = any(isinstance(n, ast.Name) and n.id in caught for n in ast.walk(call.args[0]))
            letters = sum(c.isalpha() for c in text)
            forwarded = not text.strip() or (holes_hold_caught and letters < 4)
            found.append(Raise(where, ast.unparse(call), templates, forwarded))
    return found


# ---------------------------------------------------------------------------------------------- checks


ANY = "\0"
"""In a piece: any text (a value the test formats in, ``.*`` in a pattern)."""
MAX_VALUES = 64
"""The most strings one expression of a test is taken to hold (a name bound in a long parametrize list)."""


def _regex_pieces(pattern: str) -> list[str]:
    """A regular expression as pieces of literal text with ``ANY`` wherever it matches something else: ``.``,
    ``.*``, ``\\d``, ``[...]``, an optional or repeated character; one piece per ``|`` alternative."""
    pieces, piece, i = [], "", 0
    while i < len(pattern):
        c = pattern[i]
        if c == "\\" and i + 1 < len(pattern):
            piece += ANY if pattern[i + 1].isalnum() else pattern[i + 1]  # \d, \s, \b: a class or an anchor
            i += 2
            continue
        if c == "|":
            pieces.append(piece)
            piece = ""
        elif c in "*+?":  # the character before may repeat or vanish
            piece = piece[:-1] + ANY
        elif c == "{" and re.match(r"\{\d*(,\d*)?\}", pattern[i:]):
            piece = piece[:-1] + ANY
            i = pattern.find("}", i)
        elif c == "[":
            end = pattern.find("]", i + 2)
            piece += ANY
            i = end if end > 0 else i
        elif c == "(" and pattern.startswith("(?:", i):
            i += 2
        elif c == ".":
            piece += ANY
        elif c not in "()^$":
            piece += c
        i += 1
    pieces.append(piece)
    return pieces


def _product(parts: list[list[str]]) -> list[str]:
    """Every concatenation of one string of each part, or a single ``ANY`` where there would be too many."""
    out = [""]
    for strings in parts:
        out = [a + b for a in out for b in strings]
        if len(out) > MAX_VALUES:
            return [ANY]
    return out


def _walk_scope(scope: ast.AST):
    """The nodes of a module or function, not those of the functions and classes defined in it."""
    todo = list(ast.iter_child_nodes(scope))
    while todo:
        node = todo.pop()
        yield node
        if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef, ast.Lambda)):
            todo.extend(ast.iter_child_nodes(node))


class _Checks:
    """The message checks of one test file: (where, piece) pairs."""

    def __init__(self, path: Path):
        self.path = path
        self.tree = ast.parse(path.read_text(encoding="utf-8"))
        self.parents = {child: node for node in ast.walk(self.tree) for child in ast.iter_child_nodes(node)}
        self.found: list[tuple[str, str]] = []
        self._bound: dict[ast.AST, dict[str, list[ast.AST]]] = {}
        self.calls = defaultdict(list)  # function name -> the calls of it in this file
        for node in ast.walk(self.tree):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
                self.calls[node.func.id].append(node)
        for node in ast.walk(self.tree):
            self._visit(node)

    def _add(self, node: ast.AST, expr: ast.AST, regex: bool) -> None:
        where = f"{self.path.relative_to(ROOT)}:{node.lineno}"
        for value in self._values(expr, node, 0):
            for piece in _regex_pieces(value) if regex else [value]:
                piece = piece.strip(ANY + " \n")  # a printed message ends in a newline
                if len(piece.replace(ANY, "").strip()) >= 2:
                    self.found.append((where, piece))

    def _visit(self, node: ast.AST) -> None:
        if isinstance(node, ast.Call):
            name = ast.unparse(node.func)
            if name.endswith("raises"):
                for keyword in node.keywords:
                    if keyword.arg == "match":
                        self._add(node, keyword.value, True)
            elif name.endswith(".match") or name in ("re.search", "re.match", "re.fullmatch"):
                if node.args:
                    self._add(node, node.args[0], True)
            elif name.endswith((".startswith", ".endswith")) and node.args:
                self._add(node, node.args[0], False)
        elif isinstance(node, ast.Compare) and any(isinstance(op, (ast.In, ast.Eq)) for op in node.ops):
            for side in (node.left, *node.comparators):
                if isinstance(side, (ast.Constant, ast.JoinedStr, ast.Name, ast.BinOp)):
                    self._add(node, side, False)

    def _values(self, expr: ast.AST, at: ast.AST, depth: int) -> list[str]:
        """The strings ``expr`` can hold where it is used, ``ANY`` for the parts that cannot be known here."""
        if depth > 3:
            return [ANY]
        if isinstance(expr, ast.Constant):
            return [expr.value] if isinstance(expr.value, str) else []
        if isinstance(expr, ast.JoinedStr):  # rf"{path}: {message}": path is ANY, message each string it takes
            parts = []
            for value in expr.values:
                if isinstance(value, ast.Constant):
                    parts.append([value.value])
                else:
                    parts.append([v for v in self._values(value.value, at, depth + 1) if v] or [ANY])
            return _product(parts)
        if isinstance(expr, ast.BinOp) and isinstance(expr.op, ast.Add):
            return _product([self._values(expr.left, at, depth) or [ANY], self._values(expr.right, at, depth) or [ANY]])
        if isinstance(expr, ast.Call):
            name = ast.unparse(expr.func)
            if name in ("str", "re.escape") and len(expr.args) == 1:  # str(path), re.escape(text): the text
                known = self._values(expr.args[0], at, depth + 1)
                return [re.escape(v).replace(re.escape(ANY), ANY) if name == "re.escape" else v for v in known] \
                    or [ANY]
            return [ANY]
        if isinstance(expr, (ast.Tuple, ast.List)):
            return [v for e in expr.elts for v in self._values(e, at, depth + 1)][:MAX_VALUES]
        if isinstance(expr, ast.Name):
            return self._name(expr.id, at, depth + 1)[:MAX_VALUES]
        return [ANY]

    def _strings_in(self, node: ast.AST, at: ast.AST, depth: int) -> list[str]:
        """The strings written anywhere in ``node`` (an assigned value, a parametrize list)."""
        return [v for s in ast.walk(node) if isinstance(s, ast.JoinedStr) or isinstance(s, ast.Constant)
                and isinstance(s.value, str) and not isinstance(self.parents.get(s), ast.JoinedStr)
                for v in self._values(s, at, depth)]

    def _bindings(self, scope: ast.AST) -> dict[str, list[ast.AST]]:
        """The values each name is bound to in a scope: assignments and loop iterables."""
        if scope not in self._bound:
            bound = defaultdict(list)
            for node in _walk_scope(scope):
                if isinstance(node, (ast.Assign, ast.AnnAssign)) and node.value is not None:
                    targets = node.targets if isinstance(node, ast.Assign) else [node.target]
                    for n in (n for t in targets for n in ast.walk(t) if isinstance(n, ast.Name)):
                        bound[n.id].append(node.value)
                elif isinstance(node, (ast.For, ast.comprehension)):
                    for n in (n for n in ast.walk(node.target) if isinstance(n, ast.Name)):
                        bound[n.id].append(node.iter)
            self._bound[scope] = bound
        return self._bound[scope]

    def _name(self, name: str, at: ast.AST, depth: int) -> list[str]:
        """The strings a name can hold where it is used: assignments, loops, parametrize, helper calls."""
        out = []
        function = _function(at, self.parents)
        for scope in ([function] if function is not None else []) + [self.tree]:
            for value in self._bindings(scope).get(name, []):
                out += self._strings_in(value, at, depth)
        if function is None:
            return out
        for decorator in function.decorator_list:
            if (isinstance(decorator, ast.Call) and ast.unparse(decorator.func).endswith("parametrize")
                    and len(decorator.args) >= 2):
                names = decorator.args[0]  # "change, message" or ("change", "message")
                names = names.value.split(",") if isinstance(names, ast.Constant) else \
                    [e.value for e in getattr(names, "elts", []) if isinstance(e, ast.Constant)]
                if name in [str(a).strip() for a in names]:
                    out += self._strings_in(decorator.args[1], at, depth)
        arguments = [a.arg for a in function.args.args + function.args.kwonlyargs]
        if name in arguments:  # a helper's parameter: the values it is called with in this file
            position = arguments.index(name)
            for node in self.calls.get(function.name, []):
                given = [k.value for k in node.keywords if k.arg == name]
                if position < len(node.args) and not isinstance(node.args[position], ast.Starred):
                    given.append(node.args[position])
                for value in given:
                    out += self._values(value, node, depth)
        return out


def test_checks() -> list[tuple[str, str]]:
    """Every message check of tests/: (where, piece); a piece is literal text with ``ANY`` for what the test
    leaves open, and at least 2 characters of text."""
    found = []
    for path in sorted(TESTS.rglob("*.py")):
        if path.name == Path(__file__).name or "wrong_answers" in path.parts:
            continue
        found += _Checks(path).found
    return found


test_checks.__test__ = False  # a helper, not a test


# ---------------------------------------------------------------------------------------------- matching


def _char_weight(c: str) -> float:
    return 0.0 if c == ANY else 1.0 if c.isalnum() or c > "\x7f" else 0.5


def weight(text: str) -> float:
    """Characters of text, punctuation and spaces counted half: ``": "`` between two holes says little."""
    return sum(map(_char_weight, text))


def score(piece: str, tokens: list, gains: list[float] | None = None) -> float:
    """How many characters of ``piece`` fall on the template's literal text (:func:`weight`) when the piece is
    read as a substring of a message the template produces (holes take any text); -1 if it cannot be one.
    ``gains``: the weights of the piece's characters, when the caller has them."""
    end = len(tokens)
    first = piece[:1]
    states = {j: 0.0 for j, t in enumerate(tokens) if t is None or t == first}  # where the piece can start
    gains = gains or [_char_weight(c) for c in piece]
    for i, (c, gain) in enumerate(zip(piece, gains)):
        if c == ANY:  # any text: the piece goes on anywhere after, where its next character can follow
            following = piece[i + 1:i + 2]
            moved, running = {}, -1.0
            for j in range(min(states), end):
                running = max(running, states.get(j, -1.0))
                if tokens[j] is None or tokens[j] == following:
                    moved[j] = running
            if not moved:
                return -1
            states = moved
            continue
        moved: dict[int, float] = {}
        for j, s in states.items():
            if j >= end:
                continue
            t = tokens[j]
            if t is None:  # inside a hole: it takes the character, or ends before it
                if moved.get(j, -1) < s:
                    moved[j] = s
                if j + 1 < end and tokens[j + 1] == c and moved.get(j + 2, -1) < s + gain:
                    moved[j + 2] = s + gain
            elif t == c and moved.get(j + 1, -1) < s + gain:
                moved[j + 1] = s + gain
        if not moved:
            return -1
        states = moved
    return max(states.values())


def _text_weight(tokens: list) -> float:
    """The weight of a template's text, without the punctuation around it (``": no such image"``)."""
    return weight("".join(t for t in tokens if t is not None).strip(" :;,.()'\""))


def _runs(tokens: list) -> list[str]:
    """The literal texts between the holes of a template."""
    return "".join("\0" if t is None else t for t in tokens).split("\0")


def _grams(text: str) -> set[str]:
    return {text[i:i + GRAM] for i in range(len(text) - GRAM + 1)}


def coverage(raises: list[Raise] | None = None, checks: list[tuple[str, str]] | None = None):
    """Which check covers each raise: {raise index: (where, piece)} for the raises that have one."""
    raises = package_raises() if raises is None else raises
    checks = test_checks() if checks is None else checks
    pieces: dict[str, str] = {}
    for where, piece in checks:
        pieces.setdefault(piece, where)
    texts = list(pieces)
    index = defaultdict(set)
    for k, piece in enumerate(texts):
        for gram in (g for part in piece.split(ANY) for g in _grams(part)):
            index[gram].add(k)
    literals = {r: {g for tokens in item.templates for run in _runs(tokens) for g in _grams(run)}
                for r, item in enumerate(raises) if not item.forwarded}  # the grams of each raise's text
    # grams that many raises' texts share (": expected ", ", got "): sharing only those with a raise is not
    # reason enough to score a piece against it
    frequency = Counter(g for grams in literals.values() for g in grams)
    common = {g for g, n in frequency.items() if n > COMMON * len(literals)}
    gains = [[_char_weight(c) for c in text] for text in texts]
    enough: dict[tuple[int, int], float] = {}  # (raise, piece) -> score, where it is all the raise needs
    best: dict[int, float] = defaultdict(float)  # piece -> its best score over the raises it was scored against
    for r, literal in literals.items():
        item = raises[r]
        # each template as written, and as a caller may wrap it ("{path}: {error}", "syndist predict: {error}"):
        # after "...: " (those two characters not counted)
        variants = [(tokens, 0.0, min(NEEDED, _text_weight(tokens))) for tokens in item.templates]
        wrapped = [(": " + _runs(tokens)[0][:GRAM], ([None, ":", " ", *tokens], 1.0, needed))
                   for tokens, _, needed in variants if tokens[0] is not None]
        distinctive = literal - common
        if len(distinctive) < 3:  # a generic text ("{name}: expected {pattern}, got {shape}"), or a short one
            candidates = range(len(texts))
        else:
            candidates = {k for g in distinctive for k in index.get(g, ())}
        for k in candidates:
            scored = [(score(texts[k], tokens, gains[k]) - wrap, needed) for tokens, wrap, needed in
                      variants + [w for start, w in wrapped if start in texts[k]]]
            s = max(got for got, _ in scored)
            best[k] = max(best[k], s)
            if any(got >= needed for got, needed in scored):
                enough[r, k] = s
    covered = {}
    for (r, k), s in enough.items():
        if s == best[k] and (r not in covered or s > covered[r][2]):
            covered[r] = (pieces[texts[k]], texts[k], s)
    return {r: (where, piece) for r, (where, piece, _) in covered.items()}


def _allowed(item: Raise) -> str | None:
    for key, reason in ALLOWED.items():
        module, fragment = key.split(": ", 1)
        if item.where.startswith(module + ":") and fragment in item.text:
            return reason
    return None


# ---------------------------------------------------------------------------------------------- tests


def _parsed(source: str) -> list[list]:
    return _templates(ast.parse(source, mode="eval").body)


def test_the_matcher_tells_a_precise_check_from_a_loose_one():
    (template,) = _parsed('f"{path}:{line}: expected a finite time and a speed ≥ 0, got {t}, {v}"')
    assert score("speed.csv:4: ", template) == 1.5  # the path and the line number are holes: ":: " is the text
    assert score("speed.csv:4: expected a finite time", template) == 22.0
    assert score("speed.csv:4: unreadable", template) < 2  # only as text inside the path: nothing of the raise's
    # a piece with holes aligns its parts with the template's text, in order
    assert score(f"speed.csv:4: expected a{ANY}time and a speed", template) == 25.5
    assert _regex_pieces(r"b\.png: frame is .* for 128×96\)$") == [f"b.png: frame is {ANY} for 128×96)"]
    assert _regex_pieces(r"got (SyntaxError|IndentationError) in \d+ s?") == ["got SyntaxError",
                                                                              f"IndentationError in {ANY} {ANY}"]
    assert [len(t) for t in _parsed('f"{p}: not valid {\'JSON\' if j else \'YAML\'} ({e})"')] == [21, 21]
    number = Raise("a", "", _parsed('f"{path}: expected a number, got {x}"'))
    fraction = Raise("b", "", _parsed('f"{key}: expected a number in [0, 1], got {x}"'))
    long = Raise("c", "", _parsed('"use_distance_head, use_semantic_head: expected at least one head, got neither"'))
    raises = [number, fraction, long]
    precise = "lr: expected a number in [0, 1], got 2"
    assert coverage(raises, [("t", precise)]) == {1: ("t", precise)}  # the raise it fits best, not the other
    assert coverage(raises, [("t", "csv:4: ")]) == {}  # punctuation between holes
    assert coverage(raises, [("t", "use_semantic_head")]) == {}  # a word of a long message: fewer than 20
    wrapped = f"syndist train: {ANY}: use_distance_head, use_semantic_head: expected at least one head"
    assert coverage(raises, [("t", wrapped)]) == {2: ("t", wrapped)}  # behind a caller's "...: "


@functools.lru_cache(maxsize=1)
def _report() -> tuple[list[Raise], dict]:
    """The package's raises and which check covers each, computed once for the tests below."""
    raises = package_raises()
    return raises, coverage(raises)


def test_every_raise_has_a_test_that_matches_its_message():
    raises, covered = _report()
    missing = [item for r, item in enumerate(raises)
               if not item.forwarded and r not in covered and _allowed(item) is None]
    assert not missing, (f"{len(missing)} raise(s) without a test that matches the message "
                         "(pytest.raises(..., match=...) or `assert '...' in ...`):\n"
                         + "\n".join(f"  {item.where}: raise {item.source}" for item in missing))


def test_the_allow_list_names_only_raises_without_a_test():
    raises, covered = _report()
    for key in ALLOWED:
        module, fragment = key.split(": ", 1)
        matching = [r for r, item in enumerate(raises) if item.where.startswith(module + ":") and fragment in item.text]
        assert matching, f"ALLOWED[{key!r}]: no such raise any more; remove the entry"
        assert not all(r in covered for r in matching), f"ALLOWED[{key!r}]: it has a test now; remove the entry"


if __name__ == "__main__":
    raises, covered = _report()
    forwarded = [item for item in raises if item.forwarded]
    allowed = [item for r, item in enumerate(raises) if r not in covered and not item.forwarded and _allowed(item)]
    missing = [item for r, item in enumerate(raises) if r not in covered and not item.forwarded and not _allowed(item)]
    for r, item in enumerate(raises):
        if "-v" in sys.argv and r in covered:
            print(f"covered    {item.where}: {item.source[:80]}\n           <- {covered[r][0]}: {covered[r][1]!r}")
    for item in forwarded:
        print(f"forwarded  {item.where}: {item.source[:100]}")
    for item in allowed:
        print(f"allowed    {item.where}: {item.source[:100]} ({_allowed(item)})")
    for item in missing:
        print(f"no test    {item.where}: raise {item.source}")
    print(f"{len(raises)} raises: {len(covered)} covered by a test, {len(forwarded)} forwarded, "
          f"{len(allowed)} allowed without a test, {len(missing)} without a test")
