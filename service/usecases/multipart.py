"""Streaming multipart/form-data receiver: file parts go straight to storage temp files.

Nothing is held in memory beyond one network chunk; each file's size limit is enforced while bytes arrive
(``TooLarge`` -> HTTP 413), and its sha256 is computed on the way. Text fields are few and small: at most
``MAX_TEXT_FIELDS`` of at most ``MAX_TEXT_FIELD_BYTES`` each (413 naming the field), so a body of many
small fields cannot fill the memory either (a part's headers are limited by the parser: 8 of ~4 KiB).
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from dataclasses import dataclass, field

from python_multipart.exceptions import MultipartParseError
from python_multipart.multipart import MultipartParser, parse_options_header

from service.adapters.storage import Storage, TempUpload, TooLarge

MAX_TEXT_FIELD_BYTES = 64 * 1024
MAX_TEXT_FIELDS = 50  # an upload has 6 at most (captured_at, plant_code, units and the cloud options)


class MultipartError(ValueError):
    pass


class FormTooLarge(TooLarge):
    """413 naming the field (the API's TooLarge answer): one text field too many, or a text field too long."""

    def __init__(self, field: str, message: str, limit_bytes: int) -> None:
        ValueError.__init__(self, message)  # TooLarge's own message speaks of files
        self.field = field
        self.limit_bytes = limit_bytes


@dataclass
class ReceivedForm:
    fields: dict[str, str] = field(default_factory=dict)
    files: dict[str, TempUpload] = field(default_factory=dict)
    filenames: dict[str, str] = field(default_factory=dict)
    content_types: dict[str, str] = field(default_factory=dict)

    def discard(self) -> None:
        for upload in self.files.values():
            upload.discard()
        self.files.clear()


async def receive_form(
    content_type: str,
    body: AsyncIterator[bytes],
    storage: Storage,
    *,
    file_fields: set[str],
    limit_bytes: int,
) -> ReceivedForm:
    """Parse a multipart body. Unknown file fields are rejected (clear 422) before storing a byte of them."""
    ctype, params = parse_options_header(content_type or "")
    if ctype != b"multipart/form-data":
        raise MultipartError("request body must be multipart/form-data")
    boundary = params.get(b"boundary")
    if not boundary:
        raise MultipartError("multipart/form-data without a boundary")

    form = ReceivedForm()
    state: dict[str, object] = {}
    header_field = bytearray()
    header_value = bytearray()
    headers: dict[str, str] = {}

    def on_part_begin() -> None:
        headers.clear()
        state.clear()

    def on_header_field(data: bytes, start: int, end: int) -> None:
        header_field.extend(data[start:end])

    def on_header_value(data: bytes, start: int, end: int) -> None:
        header_value.extend(data[start:end])

    def on_header_end() -> None:
        headers[header_field.decode("latin-1").lower()] = header_value.decode("latin-1")
        header_field.clear()
        header_value.clear()

    def on_headers_finished() -> None:
        disp, dparams = parse_options_header(headers.get("content-disposition", ""))
        name = dparams.get(b"name", b"").decode("utf-8", "replace")
        if disp != b"form-data" or not name:
            raise MultipartError("multipart part without a form-data name")
        if name in form.files or name in form.fields:
            raise MultipartError(f"{name}: given more than once")
        state["name"] = name
        if b"filename" in dparams:
            if name not in file_fields:
                raise MultipartError(
                    f"{name}: unexpected file field (expected one of {', '.join(sorted(file_fields))})"
                )
            upload = storage.new_upload(name, limit_bytes)
            form.files[name] = upload
            form.filenames[name] = dparams[b"filename"].decode("utf-8", "replace")
            form.content_types[name] = headers.get("content-type", "application/octet-stream")
            state["upload"] = upload
        else:
            if len(form.fields) >= MAX_TEXT_FIELDS:
                message = f"{name}: too many form fields (at most {MAX_TEXT_FIELDS} text fields)"
                raise FormTooLarge(name, message, MAX_TEXT_FIELDS * MAX_TEXT_FIELD_BYTES)
            state["text"] = bytearray()

    def on_part_data(data: bytes, start: int, end: int) -> None:
        upload = state.get("upload")
        if isinstance(upload, TempUpload):
            upload.write(data[start:end])
            return
        text = state["text"]
        assert isinstance(text, bytearray)
        text.extend(data[start:end])
        if len(text) > MAX_TEXT_FIELD_BYTES:
            name = str(state["name"])
            raise FormTooLarge(
                name,
                f"{name}: text field longer than {MAX_TEXT_FIELD_BYTES // 1024} KiB",
                MAX_TEXT_FIELD_BYTES,
            )

    def on_part_end() -> None:
        upload = state.get("upload")
        if isinstance(upload, TempUpload):
            upload.finish()
        elif "text" in state:
            raw = state["text"]
            assert isinstance(raw, bytearray)
            try:
                form.fields[str(state["name"])] = raw.decode("utf-8")
            except UnicodeDecodeError as exc:
                raise MultipartError(f"{state['name']}: not valid UTF-8 text") from exc

    parser = MultipartParser(
        boundary,
        {
            "on_part_begin": on_part_begin,
            "on_part_data": on_part_data,
            "on_part_end": on_part_end,
            "on_header_field": on_header_field,
            "on_header_value": on_header_value,
            "on_header_end": on_header_end,
            "on_headers_finished": on_headers_finished,
        },
    )
    try:
        async for chunk in body:
            parser.write(chunk)
        parser.finalize()
    except MultipartParseError as exc:
        form.discard()
        raise MultipartError(f"malformed multipart body: {exc}") from exc
    except BaseException:
        form.discard()
        raise
    missing_end = [name for name, up in form.files.items() if not up._fh.closed]
    if missing_end:
        form.discard()
        raise MultipartError(f"{missing_end[0]}: multipart body ended in the middle of the file")
    return form
