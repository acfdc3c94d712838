"""A file format for plain records that cannot carry code: NumPy arrays + JSON in one ``.npz``.

Scene shards and maps are nested dicts and lists of strings, numbers and arrays. Pickle would
store them in one call but runs whatever its bytes name when read (ARCHITECTURE.md "Trust
boundaries"), so they are stored as data only:

- every array is flattened and concatenated with the arrays of the same *label* (the path of dict
  keys leading to it, list positions collapsed: ``[].extras.pdm_states``) and dtype into one
  member ``g<N>.npy``, so a shard of 100 scenes has tens of members, not thousands;
- the rest is JSON (member ``body``, UTF-8 bytes as a uint8 array), where each array is replaced
  by ``{"@array": [group, offset, shape]}`` (``[..., 1]`` for a NumPy scalar);
- member ``header`` (JSON) names the format, its version, each group's label, dtype and size,
  and what the writer adds (a shard's tokens), so a reader checks it before reading the body.

Every member is read with ``allow_pickle=False``: an object array, the one way an ``.npy`` can
hold a pickle, is refused in one line instead of being loaded. Zip entries carry a fixed
timestamp, so the same records always give the same bytes (and the same content hash).
JSON has no tuples: a tuple comes back as a list.
"""

from __future__ import annotations

import io
import json
import math
import zipfile
from typing import Any

import numpy as np

FORMAT = "drift-records"
VERSION = 1
ARRAY_TAG = "@array"
_ZIP_TIME = (1980, 1, 1, 0, 0, 0)  # the earliest date a zip entry can hold: reproducible bytes


class RecordError(ValueError):
    """The bytes are not a readable records file; the message says why (one line)."""


def pack(records: Any, header: dict[str, Any] | None = None) -> bytes:
    """``records`` (dicts with str keys, lists, tuples, str, int, float, bool, None, NumPy arrays
    and scalars) as the bytes of a records ``.npz``; ``header`` is stored beside the groups."""
    groups: dict[tuple[str, str], int] = {}
    parts: list[list[np.ndarray]] = []
    sizes: list[int] = []
    labels: list[tuple[str, str]] = []

    def encode(value: Any, label: str) -> Any:
        scalar = isinstance(value, np.generic)
        if scalar or isinstance(value, np.ndarray):
            array = np.asarray(value)
            if array.dtype.hasobject:
                raise TypeError(f"{label}: object arrays cannot be stored (data only, no pickle)")
            key = (label, array.dtype.str)
            if key not in groups:
                groups[key] = len(parts)
                parts.append([])
                sizes.append(0)
                labels.append(key)
            index = groups[key]
            ref = [index, sizes[index], list(array.shape)] + ([1] if scalar else [])
            parts[index].append(array.reshape(-1))
            sizes[index] += array.size
            return {ARRAY_TAG: ref}
        if isinstance(value, dict):
            out = {}
            for k, v in value.items():
                if not isinstance(k, str) or k == ARRAY_TAG:
                    raise TypeError(f"{label}: dict key {k!r} cannot be stored (str keys only)")
                out[k] = encode(v, f"{label}.{k}")
            return out
        if isinstance(value, list | tuple):
            return [encode(v, f"{label}[]") for v in value]
        if value is None or isinstance(value, str | int | float):  # bool is an int
            return value
        raise TypeError(f"{label}: a {type(value).__name__} cannot be stored (data only)")

    body = encode(records, "")
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "groups": [
            {"label": label, "dtype": dtype, "size": size}
            for (label, dtype), size in zip(labels, sizes, strict=True)
        ],
        **(header or {}),
    }
    members = {"header": _json_array(meta), "body": _json_array(body)}
    for index, chunks in enumerate(parts):
        dtype = np.dtype(labels[index][1])
        members[f"g{index}"] = np.concatenate(chunks) if chunks else np.zeros(0, dtype)
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", zipfile.ZIP_STORED) as archive:
        for name, array in members.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_TIME)
            with archive.open(info, "w", force_zip64=True) as handle:
                np.lib.format.write_array(handle, np.ascontiguousarray(array), allow_pickle=False)
    return buffer.getvalue()


def _json_array(obj: Any) -> np.ndarray:
    text = json.dumps(obj, separators=(",", ":"), allow_nan=True)
    return np.frombuffer(text.encode(), dtype=np.uint8)


class RecordsFile:
    """An opened records ``.npz`` (from bytes already checked against their sha256)."""

    def __init__(self, data: bytes) -> None:
        try:
            self._npz = np.load(io.BytesIO(data), allow_pickle=False)
        except ValueError as exc:  # np.load's refusal of a bare pickle, or not an npz at all
            raise RecordError(_why(exc)) from None
        except Exception as exc:
            raise RecordError(f"not a records file ({type(exc).__name__}: {exc})") from None
        if not isinstance(self._npz, np.lib.npyio.NpzFile):
            raise RecordError("not a records file (a single array, not an .npz archive)")
        self.header = self._json("header")
        if not isinstance(self.header, dict) or self.header.get("format") != FORMAT:
            raise RecordError(f"not a {FORMAT} file (its header names another format)")
        if self.header.get("version") != VERSION:
            raise RecordError(
                f"{FORMAT} version {self.header.get('version')}, this code reads {VERSION}"
            )
        groups = self.header.get("groups")
        if not isinstance(groups, list) or not all(isinstance(g, dict) for g in groups):
            raise RecordError("header without a list of array groups")
        self._groups = groups

    def _member(self, name: str) -> np.ndarray:
        try:
            return self._npz[name]
        except KeyError:
            raise RecordError(f"member {name} missing") from None
        except ValueError as exc:
            raise RecordError(f"member {name}: {_why(exc)}") from None
        except Exception as exc:
            raise RecordError(f"member {name} unreadable ({type(exc).__name__}: {exc})") from None

    def _json(self, name: str) -> Any:
        array = self._member(name)
        if array.dtype != np.uint8 or array.ndim != 1:
            raise RecordError(f"member {name} is {array.dtype} {array.shape}, not JSON bytes")
        try:
            return json.loads(array.tobytes().decode())
        except ValueError as exc:
            raise RecordError(f"member {name} is not JSON ({exc})") from None

    def records(self) -> Any:
        """The stored records, arrays as (writable) views of their group's array."""
        flats = []
        for index, group in enumerate(self._groups):
            flat = self._member(f"g{index}")
            if (
                flat.ndim != 1
                or flat.dtype.str != group.get("dtype")
                or flat.size != group.get("size")
            ):
                raise RecordError(
                    f"member g{index} is {flat.dtype.str} {flat.shape}, the header says "
                    f"{group.get('dtype')} ({group.get('size')},)"
                )
            flats.append(flat)

        def resolve(obj: dict) -> Any:  # called by the JSON parser for every object
            ref = obj.get(ARRAY_TAG)
            if ref is None:
                return obj
            try:
                index, offset, shape = ref[0], ref[1], ref[2]
                count = math.prod(shape)
                for n in (index, offset, count, *shape):
                    if type(n) is not int or n < 0:
                        raise TypeError
                flat = flats[index]
                if offset + count > flat.size:
                    raise IndexError
                array = flat[offset : offset + count].reshape(shape)
            except (TypeError, IndexError, ValueError, KeyError):
                raise RecordError(f"bad array reference {ref!r} in the body") from None
            return array[()] if len(ref) > 3 and ref[3] == 1 else array

        array = self._member("body")
        if array.dtype != np.uint8 or array.ndim != 1:
            raise RecordError(f"member body is {array.dtype} {array.shape}, not JSON bytes")
        try:
            return json.loads(array.tobytes().decode(), object_hook=resolve)
        except RecordError:
            raise
        except ValueError as exc:
            raise RecordError(f"member body is not JSON ({exc})") from None


def _why(exc: ValueError) -> str:
    text = str(exc)
    if "pickle" in text:  # numpy: "Object arrays cannot be loaded when allow_pickle=False"
        return "holds pickled data (an object array or a pickle), refused unread: data only"
    return text.splitlines()[0] if text else type(exc).__name__
