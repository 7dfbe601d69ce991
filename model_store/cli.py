"""Command line of the model store (``python -m model_store``), for operators and scripts.

    python -m model_store [--root PATH] [--json] where
    python -m model_store list [NAME]
    python -m model_store show NAME[@REF]
    python -m model_store verify NAME[@REF]
    python -m model_store publish NAME --from DIR [--manifest FILE_OR_JSON]
    python -m model_store promote NAME VERSION ALIAS [--no-verify]
    python -m model_store unalias NAME ALIAS
    python -m model_store gc NAME --keep N
    python -m model_store copy SRC_ROOT DST_ROOT [--model NAME] [--ref NAME@REF] [--create-bucket]

A root is a folder or ``s3://bucket/prefix`` (credentials and endpoint the usual AWS way).

Tables by default, one JSON document on stdout with ``--json``. Failures exit with 1 and a
one-line ``error: ...`` on stderr (usage errors exit with 2).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

from .errors import Corrupt, ModelStoreError
from .s3 import client_errors
from .store import ModelStore, default_root


def format_bytes(n: int) -> str:
    """Human-readable size: ``512 B``, ``3.4 MB`` (powers of 1000)."""
    size = float(n)
    for unit in ("B", "kB", "MB", "GB"):
        if size < 1000 or unit == "GB":
            return f"{int(size)} {unit}" if unit == "B" else f"{size:.1f} {unit}"
        size /= 1000
    raise AssertionError("unreachable")


def format_table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """Left-aligned columns separated by two spaces, with a header line."""
    cells = [list(map(str, headers))] + [[str(c) for c in row] for row in rows]
    widths = [max(len(row[i]) for row in cells) for i in range(len(headers))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in cells)


def _aliases_by_version(store: ModelStore, name: str) -> dict[int, list[str]]:
    by_version: dict[int, list[str]] = {}
    for alias, version in store.aliases(name).items():
        by_version.setdefault(version, []).append(alias)
    versions = store.list_versions(name)
    if versions:
        by_version.setdefault(versions[-1], []).append("latest")
    return by_version


def _cmd_where(store: ModelStore, args: argparse.Namespace) -> Any:
    return {"root": str(store.root)}, str(store.root)


def _cmd_list(store: ModelStore, args: argparse.Namespace) -> Any:
    if args.name is None:
        records = []
        for name in store.list_models():
            versions = store.list_versions(name)
            records.append({"name": name, "versions": versions, "latest": versions[-1], "aliases": store.aliases(name)})
        rows = [
            [r["name"], len(r["versions"]), r["latest"], ", ".join(f"{a}={v}" for a, v in r["aliases"].items()) or "-"] for r in records
        ]
        return records, format_table(["MODEL", "VERSIONS", "LATEST", "ALIASES"], rows) if rows else "(no models)"
    by_version = _aliases_by_version(store, args.name)
    records = []
    for version in store.list_versions(args.name):
        try:
            manifest = store.read_manifest(f"{args.name}@{version}")
            files = manifest["files"]
            record = {
                "version": version,
                "created_at": manifest["created_at"],
                "files": len(files),
                "bytes": sum(f["size"] for f in files.values()),
                "error": None,
            }
        except ModelStoreError as exc:  # one bad version must not hide the others
            record = {"version": version, "created_at": None, "files": None, "bytes": None, "error": str(exc)}
        records.append({**record, "aliases": by_version.get(version, [])})
    rows = [
        [
            r["version"],
            r["created_at"] or "?",
            "?" if r["files"] is None else r["files"],
            "?" if r["bytes"] is None else format_bytes(r["bytes"]),
            ", ".join(r["aliases"]) or "-",
            "" if r["error"] is None else "unreadable manifest",
        ]
        for r in records
    ]
    table = format_table(["VERSION", "CREATED_AT", "FILES", "SIZE", "ALIASES", ""], rows)
    return records, table if rows else f"(model {args.name!r} has no versions)"


def _cmd_show(store: ModelStore, args: argparse.Namespace) -> Any:
    resolved = store.resolve(args.ref)
    manifest = store.read_manifest(resolved)
    aliases = _aliases_by_version(store, resolved.name).get(resolved.version, [])
    record = {
        "name": resolved.name,
        "version": resolved.version,
        "path": store.location(resolved),
        "aliases": aliases,
        "manifest": manifest,
    }
    summary = [
        ["ref", resolved.ref],
        ["path", store.location(resolved)],
        ["aliases", ", ".join(aliases) or "-"],
        ["created_at", manifest["created_at"]],
        ["format_version", manifest["format_version"]],
    ]
    for key in ("command", "code_revision", "seed"):
        if key in manifest:
            summary.append([key, manifest[key]])
    metrics = manifest.get("metrics")
    if isinstance(metrics, dict):
        summary += [[f"metrics.{k}", v] for k, v in sorted(metrics.items()) if not isinstance(v, (dict, list))]
    shown = {"created_at", "format_version", "command", "code_revision", "seed", "metrics", "files", "name", "version", "manifest_sha256"}
    other = sorted(set(manifest) - shown)
    if other:
        summary.append(["other keys", ", ".join(other) + " (see --json)"])
    files = [[n, format_bytes(f["size"]), f["sha256"][:16]] for n, f in sorted(manifest["files"].items())]
    text = format_table(["KEY", "VALUE"], summary) + "\n\n" + format_table(["FILE", "SIZE", "SHA256"], files)
    return record, text


def _cmd_verify(store: ModelStore, args: argparse.Namespace) -> Any:
    resolved = store.resolve(args.ref)
    manifest = store.verify(resolved)
    files = manifest["files"]
    total = sum(f["size"] for f in files.values())
    record = {"ref": resolved.ref, "ok": True, "files": len(files), "bytes": total, "problems": {}}
    return record, f"OK {resolved.ref}: {len(files)} files, {format_bytes(total)} match the manifest"


def _read_manifest_arg(value: str | None) -> dict[str, Any]:
    if value is None:
        return {}
    text = value if value.lstrip().startswith("{") else Path(value).read_text()
    try:
        manifest = json.loads(text)
    except ValueError as exc:
        raise ValueError(f"--manifest is not valid JSON: {exc}") from None
    if not isinstance(manifest, dict):
        raise ValueError("--manifest must be a JSON object")
    return manifest


def _cmd_publish(store: ModelStore, args: argparse.Namespace) -> Any:
    version = store.publish(args.name, Path(args.source), _read_manifest_arg(args.manifest))
    resolved = store.resolve(f"{args.name}@{version}")
    record = {"name": resolved.name, "version": version, "path": store.location(resolved)}
    return record, f"published {resolved.ref} at {store.location(resolved)}"


def _cmd_promote(store: ModelStore, args: argparse.Namespace) -> Any:
    resolved = store.promote(args.name, args.version, args.alias, verify=not args.no_verify)
    record = {"name": resolved.name, "alias": args.alias, "version": resolved.version}
    return record, f"{resolved.name}@{args.alias} -> {resolved.version}"


def _cmd_unalias(store: ModelStore, args: argparse.Namespace) -> Any:
    store.remove_alias(args.name, args.alias)
    return {"name": args.name, "alias": args.alias, "removed": True}, f"removed {args.name}@{args.alias}"


def _cmd_gc(store: ModelStore, args: argparse.Namespace) -> Any:
    report = store.gc(args.name, args.keep, stale_tmp_s=args.stale_tmp_hours * 3600.0)
    fmt = lambda xs: ", ".join(map(str, xs)) or "-"  # noqa: E731
    rows = [["removed", fmt(report.removed)], ["kept", fmt(report.kept)], ["cleaned", fmt(report.cleaned)]]
    return asdict(report), format_table(["GC " + args.name, ""], rows)


def _cmd_copy(store: ModelStore, args: argparse.Namespace) -> Any:
    from .copy import copy_store

    src, dst = ModelStore(args.src), ModelStore(args.dst)
    if args.create_bucket:
        create = getattr(getattr(dst, "backend", None), "create_bucket", None)
        if create is None:
            raise ValueError(f"--create-bucket needs an s3:// destination, got {args.dst}")
        create()
    report = copy_store(src, dst, args.model, args.ref)
    rows = [
        [
            name,
            ", ".join(map(str, report.copied[name])) or "-",
            ", ".join(map(str, report.skipped[name])) or "-",
            ", ".join(f"{a}={v}" for a, v in report.aliases[name].items()) or "-",
        ]
        for name in report.copied
    ]
    text = format_table(["MODEL", "COPIED", "ALREADY THERE", "ALIASES"], rows) if rows else "(no models)"
    return {"src": str(src.root), "dst": str(dst.root), **asdict(report)}, f"{text}\n{format_bytes(report.bytes)} copied to {dst.root}"


def build_parser() -> argparse.ArgumentParser:
    """The argument parser; ``--root`` and ``--json`` work before or after the command."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--root", default=argparse.SUPPRESS, help="store folder or s3://bucket/prefix (default: $POSE_MODEL_STORE or the bundled store)"
    )
    common.add_argument("--json", action="store_true", default=argparse.SUPPRESS, help="print one JSON document")
    parser = argparse.ArgumentParser(prog="python -m model_store", description=__doc__.split("\n")[0], parents=[common])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def add(name: str, func: Any, help_text: str) -> argparse.ArgumentParser:
        p = sub.add_parser(name, parents=[common], help=help_text, description=help_text)
        p.set_defaults(func=func)
        return p

    add("where", _cmd_where, "print the store root in use")
    add("list", _cmd_list, "list models, or the versions of NAME").add_argument("name", nargs="?", metavar="NAME")
    add("show", _cmd_show, "show a version's manifest").add_argument("ref", metavar="NAME[@REF]")
    add("verify", _cmd_verify, "check a version's files against its manifest").add_argument("ref", metavar="NAME[@REF]")
    p = add("publish", _cmd_publish, "publish the files of DIR as the next version of NAME")
    p.add_argument("name", metavar="NAME")
    p.add_argument("--from", dest="source", required=True, metavar="DIR", help="folder of plain files")
    p.add_argument("--manifest", metavar="FILE_OR_JSON", help="JSON object: a file path or inline '{...}'")
    p = add("promote", _cmd_promote, "point ALIAS of NAME at VERSION (a number, latest or an alias)")
    p.add_argument("name", metavar="NAME")
    p.add_argument("version", metavar="VERSION")
    p.add_argument("alias", metavar="ALIAS")
    p.add_argument("--no-verify", action="store_true", help="do not verify the version first")
    p = add("unalias", _cmd_unalias, "remove ALIAS of NAME")
    p.add_argument("name", metavar="NAME")
    p.add_argument("alias", metavar="ALIAS")
    p = add("gc", _cmd_gc, "remove old versions of NAME that no alias points at")
    p.add_argument("name", metavar="NAME")
    p.add_argument("--keep", type=int, required=True, metavar="N", help="newest versions to keep (>= 1)")
    p.add_argument(
        "--stale-tmp-hours", type=float, default=1.0, metavar="H", help="delete unfinished publishes older than H hours (default 1)"
    )
    p = add("copy", _cmd_copy, "copy every version and alias from SRC_ROOT to DST_ROOT (numbers kept)")
    p.add_argument("src", metavar="SRC_ROOT", help="folder or s3://bucket/prefix")
    p.add_argument("dst", metavar="DST_ROOT", help="folder or s3://bucket/prefix")
    p.add_argument("--model", action="append", metavar="NAME", help="only this model (repeatable)")
    p.add_argument("--ref", metavar="NAME@REF", help="only this version (and the aliases pointing at it)")
    p.add_argument("--create-bucket", action="store_true", help="create the destination bucket when it is missing")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; return the exit code (0 ok, 1 failure, 2 usage)."""
    args = build_parser().parse_args(argv)
    as_json = getattr(args, "json", False)
    try:
        store = ModelStore(getattr(args, "root", None) or default_root())
        record, text = args.func(store, args)
    except (ModelStoreError, ValueError, TypeError, OSError, ImportError, *client_errors()) as exc:  # type: ignore[misc]  # a tuple built at run time
        if as_json and args.command == "verify" and isinstance(exc, Corrupt):
            print(json.dumps({"ref": exc.ref, "ok": False, "problems": exc.problems}, indent=2))
        message = " ".join(str(exc).split())  # one line, whatever the exception text holds
        print(f"error: {message}", file=sys.stderr)
        return 1
    try:
        print(json.dumps(record, indent=2, default=str) if as_json else text, flush=True)
    except BrokenPipeError:
        # The reader left early (`... | head`): the command itself succeeded. Point stdout at
        # /dev/null so that the interpreter's final flush does not raise a second time.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return 0
