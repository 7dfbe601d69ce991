"""Helpers for the deployment tests: metric names in PromQL and dashboards, compose profiles.

`dashboard_metric_names(path)` is the one other tests use: every metric family a Grafana dashboard
queries, so that a test against a running service can check that each one is exposed.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable, Iterator, Mapping
from pathlib import Path
from typing import Any

__all__ = [
    "HISTOGRAM_SUFFIXES",
    "active_profiles",
    "api_metric_names",
    "dashboard_exprs",
    "dashboard_metric_names",
    "dockerfile_instructions",
    "dockerignore_excludes",
    "enabled_services",
    "metric_family",
    "promql_metric_names",
    "read_dotenv",
    "unmet_dependencies",
]

HISTOGRAM_SUFFIXES = ("_bucket", "_sum", "_count")

# Words of PromQL that are not metric names (keywords are case-insensitive in PromQL).
_KEYWORDS = frozenset("and or unless bool offset atan2 by without on ignoring group_left group_right inf nan".split())
_GROUPING = frozenset("by without on ignoring group_left group_right".split())
_AGGREGATIONS = frozenset("sum min max avg group stddev stdvar count count_values bottomk topk quantile limitk limit_ratio".split())
_IDENT = re.compile(r"[A-Za-z_:][A-Za-z0-9_:]*")
_NUMBER = re.compile(r"(?:0[xX][0-9A-Fa-f]+|[0-9]*\.?[0-9]+(?:[eE][+-]?[0-9]+)?)[A-Za-z0-9_]*")
# Grafana template variables: $var, ${var}, ${var:format}, [[var]].
_GRAFANA_VAR = re.compile(r"\$\{[^}]*\}|\$[A-Za-z0-9_]+|\[\[[A-Za-z0-9_]+(?::[A-Za-z0-9_]+)?\]\]")
_MATCH_OPS = ("=~", "!~", "!=", "=")


def metric_family(name: str) -> str:
    """The family of an exposed series name: `x_bucket`, `x_sum`, `x_count` -> `x`."""
    for suffix in HISTOGRAM_SUFFIXES:
        if name.endswith(suffix) and len(name) > len(suffix):
            return name[: -len(suffix)]
    return name


def _skip_string(expr: str, i: int) -> int:
    """Index just past the string literal starting at `expr[i]` (", ' or `)."""
    quote = expr[i]
    j = i + 1
    while j < len(expr):
        if expr[j] == "\\" and quote != "`":
            j += 2
            continue
        if expr[j] == quote:
            return j + 1
        j += 1
    raise ValueError(f"unterminated string literal at offset {i} in PromQL {expr!r}")


def _read_string(expr: str, i: int) -> tuple[str, int]:
    end = _skip_string(expr, i)
    body = expr[i + 1 : end - 1]
    if expr[i] != "`":
        body = re.sub(r"\\(.)", r"\1", body)
    return body, end


def _skip_ws(expr: str, i: int) -> int:
    while i < len(expr):
        if expr[i].isspace():
            i += 1
        elif expr[i] == "#":  # comment to the end of the line
            while i < len(expr) and expr[i] != "\n":
                i += 1
        else:
            break
    return i


def _matcher_block(expr: str, i: int) -> tuple[set[str], int]:
    """Parse `{...}` at `expr[i]`: metric names given as `__name__="x"` or a bare "x", and the end."""
    names: set[str] = set()
    j = i + 1
    label: str | None = None
    op: str | None = None
    while True:
        j = _skip_ws(expr, j)
        if j >= len(expr):
            raise ValueError(f"unbalanced '{{' at offset {i} in PromQL {expr!r}")
        c = expr[j]
        if c == "}":
            return names, j + 1
        if c == ",":
            label, op, j = None, None, j + 1
        elif c in "\"'`":
            value, j = _read_string(expr, j)
            if label is None:  # a quoted metric or label name (Prometheus 3)
                k = _skip_ws(expr, j)
                if expr.startswith(_MATCH_OPS, k):
                    label = value
                else:
                    names.add(value)
            elif label == "__name__" and op == "=":
                names.add(value)
        elif m := _GRAFANA_VAR.match(expr, j):
            j = m.end()
        elif m := _IDENT.match(expr, j):
            label, j = m.group(), m.end()
        elif op_match := next((o for o in _MATCH_OPS if expr.startswith(o, j)), None):
            op, j = op_match, j + len(op_match)
        else:
            raise ValueError(f"unexpected {c!r} at offset {j} in label matchers of PromQL {expr!r}")


def _skip_brackets(expr: str, i: int) -> int:
    """Index just past the `[...]` range or subquery starting at `expr[i]`."""
    depth = 0
    j = i
    while j < len(expr):
        if expr[j] == "[":
            depth += 1
        elif expr[j] == "]":
            depth -= 1
            if depth == 0:
                return j + 1
        j += 1
    raise ValueError(f"unbalanced '[' at offset {i} in PromQL {expr!r}")


def _skip_label_list(expr: str, i: int) -> int:
    """After a grouping keyword: skip its `(label, ...)` list when there is one."""
    j = _skip_ws(expr, i)
    if j < len(expr) and expr[j] == "(":
        end = expr.find(")", j)
        if end < 0:
            raise ValueError(f"unbalanced '(' at offset {j} in PromQL {expr!r}")
        return end + 1
    return i


def promql_metric_names(expr: str) -> set[str]:
    """Metric names a PromQL expression selects (as written: `x_bucket` stays `x_bucket`).

    Functions and aggregations (`rate(`, `sum by (le) (`), keywords, label names in matchers and
    grouping lists, string and number literals, durations and Grafana variables (`$__rate_interval`,
    `${var}`, `[[var]]`) are not metric names. `{__name__="x"}` selects `x`.

    Raises:
        ValueError: unterminated string, unbalanced brackets or an unexpected character.
    """
    names: set[str] = set()
    depth = 0
    i = 0
    n = len(expr)
    while True:
        i = _skip_ws(expr, i)
        if i >= n:
            break
        c = expr[i]
        if c in "\"'`":
            i = _skip_string(expr, i)
        elif m := _GRAFANA_VAR.match(expr, i):
            i = m.end()
        elif c == "{":
            found, i = _matcher_block(expr, i)
            names |= found
        elif c == "[":
            i = _skip_brackets(expr, i)
        elif c == "(":
            depth += 1
            i += 1
        elif c == ")":
            depth -= 1
            if depth < 0:
                raise ValueError(f"unbalanced ')' at offset {i} in PromQL {expr!r}")
            i += 1
        elif c.isdigit() or (c == "." and i + 1 < n and expr[i + 1].isdigit()):
            i = _NUMBER.match(expr, i).end()  # type: ignore[union-attr]  # a digit always matches
        elif m := _IDENT.match(expr, i):
            word, i = m.group(), m.end()
            lower = word.lower()
            after = _skip_ws(expr, i)
            following = _IDENT.match(expr, after)
            if lower in _GROUPING:
                i = _skip_label_list(expr, i)
            elif lower in _KEYWORDS:
                pass
            elif after < n and expr[after] == "(":
                pass  # a function or an aggregation: its arguments are read next
            elif lower in _AGGREGATIONS and following and following.group().lower() in ("by", "without"):
                pass  # `sum by (le) (...)`
            else:
                names.add(word)
        elif c in "+-*/%^=!<>,@:~":
            i += 1
        else:
            raise ValueError(f"unexpected {c!r} at offset {i} in PromQL {expr!r}")
    if depth != 0:
        raise ValueError(f"unbalanced '(' in PromQL {expr!r}")
    return names


def _split_top_level_args(text: str) -> list[str]:
    args, depth, start, i = [], 0, 0, 0
    while i < len(text):
        c = text[i]
        if c in "\"'`":
            i = _skip_string(text, i)
            continue
        if c in "({[":
            depth += 1
        elif c in ")}]":
            depth -= 1
        elif c == "," and depth == 0:
            args.append(text[start:i])
            start = i + 1
        i += 1
    args.append(text[start:])
    return [a.strip() for a in args]


def _variable_query_exprs(query: str) -> list[str]:
    """The PromQL inside a Grafana Prometheus variable query (`label_values(sel, label)`, ...)."""
    query = query.strip()
    m = re.fullmatch(r"(label_values|query_result|metrics|label_names)\s*\((.*)\)", query, flags=re.S)
    if m is None:
        return [query] if query else []
    func, inner = m.group(1), m.group(2)
    if func == "query_result":
        return [inner]
    if func == "label_values":
        args = _split_top_level_args(inner)
        return args[:1] if len(args) == 2 else []  # label_values(label) selects no metric
    return []  # metrics(regex), label_names(): no selector


def dashboard_exprs(dashboard: Mapping[str, Any]) -> Iterator[str]:
    """Every PromQL expression of a dashboard: panel (and nested row) targets, annotations,
    and the selectors in template variable queries."""

    def walk(node: Any) -> Iterator[str]:
        if isinstance(node, Mapping):
            expr = node.get("expr")
            if isinstance(expr, str) and expr.strip():
                yield expr
            for key, value in node.items():
                if key != "templating":
                    yield from walk(value)
        elif isinstance(node, list):
            for item in node:
                yield from walk(item)

    yield from walk(dashboard)
    for variable in dashboard.get("templating", {}).get("list", []):
        if variable.get("type") != "query":
            continue
        query = variable.get("query", "")
        if isinstance(query, Mapping):
            query = query.get("query", "")
        if isinstance(query, str):
            yield from _variable_query_exprs(query)


def dashboard_metric_names(path: str | Path) -> set[str]:
    """Metric families queried by the Grafana dashboard JSON at `path`.

    Histogram series are reported by family (`pose_request_duration_seconds_bucket` ->
    `pose_request_duration_seconds`); counters keep their exposed name (`pose_requests_total`).

    Raises:
        ValueError: the file is not a JSON object, or one of its expressions does not parse
            (the message names it).
    """
    dashboard = json.loads(Path(path).read_text(encoding="utf-8"))
    if not isinstance(dashboard, dict):
        raise ValueError(f"{path}: a dashboard is a JSON object, got {type(dashboard).__name__}")
    names: set[str] = set()
    for expr in dashboard_exprs(dashboard):
        names |= {metric_family(name) for name in promql_metric_names(expr)}
    return names


def api_metric_names(api_md: str | Path) -> set[str]:
    """Metric names of the table under the "Prometheus metrics" heading of API.md."""
    text = Path(api_md).read_text(encoding="utf-8")
    m = re.search(r"^#+ [^\n]*Prometheus metrics[^\n]*\n(.*?)(?=^#+ |\Z)", text, flags=re.M | re.S)
    if m is None:
        raise ValueError(f"{api_md}: no 'Prometheus metrics' section")
    names = set(re.findall(r"^\|\s*`([A-Za-z_:][A-Za-z0-9_:]*)`\s*\|", m.group(1), flags=re.M))
    if not names:
        raise ValueError(f"{api_md}: the 'Prometheus metrics' section has no table of `metric` rows")
    return names


# ---------------------------------------------------------------- compose


def read_dotenv(path: str | Path) -> dict[str, str]:
    """KEY=VALUE lines of a compose `.env` file (comments, blank lines and quotes handled)."""
    values: dict[str, str] = {}
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        line = line.strip()
        if not line or line.startswith("#") or "=" not in line:
            continue
        key, value = line.split("=", 1)
        value = value.strip()
        if len(value) >= 2 and value[0] == value[-1] and value[0] in "\"'":
            value = value[1:-1]
        values[key.strip()] = value
    return values


def active_profiles(cli_profiles: Iterable[str], environ: Mapping[str, str], dotenv: Mapping[str, str]) -> list[str]:
    """Profiles compose enables: the --profile flags, else COMPOSE_PROFILES from the shell,
    else from `.env` (docker-compose 1.28+ and docker compose v2 agree on this)."""
    given = list(cli_profiles)
    if given:
        return given
    value = environ.get("COMPOSE_PROFILES") or dotenv.get("COMPOSE_PROFILES") or ""
    return [p.strip() for p in value.split(",") if p.strip()]


def enabled_services(config: Mapping[str, Any], profiles: Iterable[str], targets: Iterable[str] = ()) -> set[str]:
    """Services of a resolved compose config that `up` starts: those without profiles, those
    sharing a profile with `profiles`, and the ones named on the command line (`targets`)."""
    wanted = set(profiles)
    services = config.get("services", {})
    enabled = {name for name, svc in services.items() if not svc.get("profiles") or wanted & set(svc["profiles"])}
    unknown = set(targets) - set(services)
    if unknown:
        raise ValueError(f"no such services: {sorted(unknown)}")
    return enabled | set(targets)


def unmet_dependencies(config: Mapping[str, Any], enabled: Iterable[str]) -> dict[str, list[str]]:
    """For each enabled service, the `depends_on` services that are not enabled (compose refuses
    to start those); empty when every dependency is met."""
    enabled = set(enabled)
    services = config.get("services", {})
    unmet: dict[str, list[str]] = {}
    for name in sorted(enabled):
        deps = services[name].get("depends_on", [])
        missing = sorted(set(deps) - enabled)  # a list or a {name: {condition: ..}} mapping
        if missing:
            unmet[name] = missing
    return unmet


# ---------------------------------------------------------------- Dockerfiles


def dockerfile_instructions(path: str | Path) -> list[tuple[str, str]]:
    """(INSTRUCTION, arguments) of a Dockerfile, continuation lines joined, comments dropped."""
    instructions: list[tuple[str, str]] = []
    pending = ""
    for raw in Path(path).read_text(encoding="utf-8").splitlines():
        line = raw.strip()
        if not pending and (not line or line.startswith("#")):
            continue
        if pending and line.startswith("#"):
            continue  # comments inside a continued instruction
        if line.endswith("\\"):
            pending += line[:-1] + " "
            continue
        full = (pending + line).strip()
        pending = ""
        if full:
            keyword, _, args = full.partition(" ")
            instructions.append((keyword.upper(), args.strip()))
    if pending.strip():
        raise ValueError(f"{path}: the last instruction ends with a line continuation")
    return instructions


def _dockerignore_regex(pattern: str) -> re.Pattern[str]:
    """A .dockerignore pattern (Go filepath.Match plus `**`) as a regex over `/` paths."""
    out, i = "", 0
    while i < len(pattern):
        if pattern.startswith("**/", i):
            out, i = out + "(?:.*/)?", i + 3
        elif pattern.startswith("**", i):
            out, i = out + ".*", i + 2
        elif pattern[i] == "*":
            out, i = out + "[^/]*", i + 1
        elif pattern[i] == "?":
            out, i = out + "[^/]", i + 1
        else:
            out, i = out + re.escape(pattern[i]), i + 1
    return re.compile(out + r"\Z")


def dockerignore_excludes(patterns: Iterable[str], path: str) -> bool:
    """Whether a build context path (relative, `/`-separated) is left out by these .dockerignore
    lines: a pattern matches the path or one of its parent folders; the last match wins, `!`
    re-includes."""
    parts = path.strip("/").split("/")
    prefixes = ["/".join(parts[: k + 1]) for k in range(len(parts))]
    excluded = False
    for line in patterns:
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        negate = line.startswith("!")
        regex = _dockerignore_regex(line[1:].strip().strip("/") if negate else line.strip("/"))
        if any(regex.match(p) for p in prefixes):
            excluded = not negate
    return excluded
