"""`python -m service [--host H] [--port P] [--model NAME@REF] [--model-store PATH] [--device auto|cpu|cuda] ...`

Every flag has a `POSE_*` environment variable (`--queue-size` <-> `POSE_QUEUE_SIZE`, nested
estimator knobs `--estimator.ransac-iterations` <-> `POSE_ESTIMATOR__RANSAC_ITERATIONS`); flags
win. Run `python -m service --help` for the list.
"""

from __future__ import annotations

import sys

import uvicorn
from pydantic import ValidationError

from service.settings import Settings, parse_cli


def serve(settings: Settings) -> None:
    """Run the app under uvicorn until SIGINT / SIGTERM (in-flight requests finish first)."""
    from service.app import create_app
    from service.logging import configure_logging

    configure_logging(settings.log_level, settings.log_format)
    from service.server import uvicorn_config

    app = create_app(settings)
    uvicorn.Server(uvicorn_config(app, settings)).run()


def main(argv: list[str] | None = None) -> int:
    try:
        settings = parse_cli(sys.argv[1:] if argv is None else argv)
    except ValidationError as exc:
        problems = "\n".join(f"  {'.'.join(str(p) for p in e['loc']) or '?'}: {e['msg']}" for e in exc.errors())
        print(f"invalid settings:\n{problems}", file=sys.stderr)
        return 2
    try:
        serve(settings)
    except ValueError as exc:  # e.g. --device cuda without CUDA
        print(f"cannot start: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
