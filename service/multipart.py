"""Streaming multipart/form-data reader that keeps every part in memory.

Starlette's form parser spools large uploads to temporary files; this one never touches the file
system (the body size is already bounded by `BodyLimitMiddleware`, so memory is bounded too).
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from dataclasses import dataclass

from python_multipart.exceptions import FormParserError, MultipartParseError
from python_multipart.multipart import MultipartParser, parse_options_header

from service.errors import ApiError

__all__ = ["FormPart", "is_multipart", "multipart_boundary", "read_multipart"]

MAX_PARTS = 32


@dataclass(frozen=True)
class FormPart:
    """One part of a multipart body: its form field name, raw bytes and optional file metadata."""

    name: str
    data: bytes
    filename: str | None = None
    content_type: str | None = None


def is_multipart(content_type: str | None) -> bool:
    """Whether a Content-Type header value is multipart/form-data."""
    if not content_type:
        return False
    media_type, _ = parse_options_header(content_type)
    return media_type.lower() == b"multipart/form-data"


def multipart_boundary(content_type: str) -> bytes:
    """The boundary parameter of a multipart/form-data Content-Type, or 400 when it is missing."""
    _, params = parse_options_header(content_type)
    boundary = params.get(b"boundary")
    if not boundary:
        raise ApiError(400, "invalid_multipart", "the Content-Type multipart/form-data header has no boundary parameter")
    return boundary


class _Collector:
    """Callbacks of `MultipartParser` that assemble parts; errors are raised after `write`."""

    def __init__(self) -> None:
        self.parts: dict[str, FormPart] = {}
        self.finished = False
        self._header_field = bytearray()
        self._header_value = bytearray()
        self._headers: dict[bytes, bytes] = {}
        self._chunks: list[bytes] = []

    def callbacks(self) -> dict:
        return {
            "on_part_begin": self._part_begin,
            "on_header_field": lambda data, start, end: self._header_field.extend(data[start:end]),
            "on_header_value": lambda data, start, end: self._header_value.extend(data[start:end]),
            "on_header_end": self._header_end,
            "on_part_data": lambda data, start, end: self._chunks.append(bytes(data[start:end])),
            "on_part_end": self._part_end,
            "on_end": self._end,
        }

    def _part_begin(self) -> None:
        self._headers = {}
        self._chunks = []

    def _header_end(self) -> None:
        self._headers[bytes(self._header_field).lower()] = bytes(self._header_value)
        self._header_field.clear()
        self._header_value.clear()

    def _part_end(self) -> None:
        disposition = self._headers.get(b"content-disposition")
        if disposition is None:
            raise ApiError(400, "invalid_multipart", "a multipart part has no Content-Disposition header")
        _, options = parse_options_header(disposition)
        name = options.get(b"name")
        if not name:
            raise ApiError(400, "invalid_multipart", "a multipart part has no name in its Content-Disposition")
        field = name.decode("utf-8", "replace")
        if field in self.parts:
            raise ApiError(400, "invalid_multipart", f"part {field!r} is given twice; send each part once")
        if len(self.parts) >= MAX_PARTS:
            raise ApiError(400, "invalid_multipart", f"more than {MAX_PARTS} parts; send only the parts of the API")
        filename = options.get(b"filename")
        content_type = self._headers.get(b"content-type")
        self.parts[field] = FormPart(
            name=field,
            data=b"".join(self._chunks),
            filename=filename.decode("utf-8", "replace") if filename is not None else None,
            content_type=content_type.decode("latin-1") if content_type is not None else None,
        )
        self._chunks = []

    def _end(self) -> None:
        self.finished = True


async def read_multipart(chunks: AsyncIterator[bytes], content_type: str) -> dict[str, FormPart]:
    """Parse a multipart/form-data body streamed as `chunks` into {field name: part}.

    Raises:
        ApiError: 400 invalid_multipart when the body is malformed, truncated, names a part twice
            or has too many parts.
    """
    collector = _Collector()
    parser = MultipartParser(multipart_boundary(content_type), collector.callbacks())
    try:
        async for chunk in chunks:
            if chunk:
                parser.write(chunk)
        parser.finalize()
    except (MultipartParseError, FormParserError) as exc:
        raise ApiError(400, "invalid_multipart", f"the multipart body is malformed: {exc}") from None
    if not collector.finished:
        raise ApiError(400, "invalid_multipart", "the multipart body ends before its closing boundary")
    return collector.parts
