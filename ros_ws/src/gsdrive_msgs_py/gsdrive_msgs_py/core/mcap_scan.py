"""The one scan over an MCAP's records, shared by the episode reader (`episode.py`) and the
recovery of damaged files (`reindex.py`), so both accept and refuse the same bytes.

    with open(path, 'rb') as f:
        counted = CountingFile(f)
        try:
            for record in scan_records(counted):
                ...                          # counted.count: bytes consumed so far
        except MCAP_READ_ERRORS as exc:      # a truncated or corrupt record
            ...

Chunk and data-section CRCs are checked, chunks are opened into their records, and a
record longer than RECORD_SIZE_LIMIT is damage: a corrupt length field would otherwise have
the reader allocate up to the length it claims before finding the file shorter.
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from typing import Any

import zstandard
from mcap.exceptions import McapError
from mcap.records import McapRecord
from mcap.stream_reader import StreamReader

# Records longer than this [bytes] are refused as corrupt. The recorders write 1 MiB chunks
# and no message of the contract comes near it (a 1600x900 rgb8 image is 4.3 MB).
RECORD_SIZE_LIMIT = 1 << 30

# What the mcap StreamReader raises at a truncated or corrupt record.
MCAP_READ_ERRORS = (
    McapError,
    EOFError,
    struct.error,
    zstandard.ZstdError,
    ValueError,
    UnicodeDecodeError,
    KeyError,
    IndexError,
    AssertionError,
)


class CountingFile:
    """File wrapper that remembers how many bytes were consumed."""

    def __init__(self, f: Any) -> None:
        self._f, self.count = f, 0

    def read(self, n: int = -1) -> bytes:
        data = self._f.read(n)
        self.count += len(data)
        return data


def scan_records(counted: CountingFile) -> Iterator[McapRecord]:
    """The records of an MCAP stream in file order (chunks opened), CRCs checked.

    Raises (while iterating):
        One of MCAP_READ_ERRORS at the first truncated or corrupt record; `counted.count`
        then says how far the scan got.
    """
    return StreamReader(counted, validate_crcs=True, record_size_limit=RECORD_SIZE_LIMIT).records
