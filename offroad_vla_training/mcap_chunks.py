"""Indexed MCAP files read chunk by chunk, messages as zero-copy views (the bag fast path).

Why by hand: rosbags and the ``mcap`` library build Python objects and copy the bytes of every
message (6-10 us a message on our machines, and a copy of every camera frame), so merely
reading a bag with them costs more than everything else the conversion does. This module maps
the file, reads the summary section once (channels and the chunk index) and walks each
chunk's records with ``struct``: a message costs about a microsecond, and the bytes of a
message that is not wanted (or an image that is skipped) are never touched.

Only what the MCAP specification (https://mcap.dev/spec) fixes is relied on. Records are
``opcode (uint8), length (uint64), body``, little endian. The footer (the last record before
the closing magic) holds the offset of the summary section, whose Channel records (``id
uint16, schema_id uint16, topic string, ...``) and ChunkIndex records (``start, end, offset,
length, message index offsets, message index length, compression, compressed size,
uncompressed size``) are all that is read up front. A Chunk holds ``start, end, uncompressed
size, uncompressed crc (uint32, 0 = none), compression string, records (uint64 length +
bytes)``; a Message record ``channel_id uint16, sequence uint32, log_time uint64,
publish_time uint64, data``. Strings are a uint32 length and UTF-8 bytes.

Messages come out in the order ``rosbags.rosbag2.Reader.messages`` gives them: by log time,
ties in file order. That holds for a sequential walk when the chunks do not overlap in time
(what recorders write); ``IndexedMcap`` refuses files where they do (``McapLayoutError``, the
caller then uses rosbags), and sorts the messages inside a chunk when they are out of order.
Like rosbags, a chunk's checksum is verified when the writer stored one, and messages outside
their chunk's declared time range are left out.
"""
from __future__ import annotations

import mmap
import os
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Iterator, List, Optional, Sequence

MAGIC = b'\x89MCAP0\r\n'
OP_FOOTER, OP_CHANNEL, OP_MESSAGE, OP_CHUNK, OP_CHUNK_INDEX = 0x02, 0x04, 0x05, 0x06, 0x08
# The summary section ends at a SummaryOffset run or at the footer.
OP_SUMMARY_OFFSET = 0x0E
FOOTER_SIZE = 1 + 8 + 8 + 8 + 4  # opcode, length, summary_start, summary_offset_start, crc

_RECORD = struct.Struct('<BQ')
_MESSAGE = struct.Struct('<HIQQ')
_U16, _U32, _U64 = struct.Struct('<H'), struct.Struct('<I'), struct.Struct('<Q')
_CHUNK_HEAD = struct.Struct('<QQQI')
_CHUNK_INDEX_HEAD = struct.Struct('<QQQQ')


class McapLayoutError(ValueError):
    """The file is not an indexed MCAP this reader handles (no summary, no chunk index,
    chunks overlapping in time, an unknown compression): read it another way."""


class McapDataError(ValueError):
    """A chunk or record that contradicts the file's own index or lengths (a corrupt file)."""


@dataclass(frozen=True)
class ChunkEntry:
    """One ChunkIndex record: where a chunk is and what it holds."""

    start_ns: int
    end_ns: int
    offset: int
    length: int
    channels: frozenset  # channel ids with a message index (empty: none written)
    compression: str
    compressed_size: int
    uncompressed_size: int


@dataclass
class MessageBlock:
    """Messages of one chunk that were asked for, in log order: topic, log time (ns) and a
    read-only view of the serialized (CDR) bytes, per message."""

    topics: List[str] = field(default_factory=list)
    log_ns: List[int] = field(default_factory=list)
    data: List[memoryview] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.topics)


def _string(buf, pos: int):
    (n,) = _U32.unpack_from(buf, pos)
    end = pos + 4 + n
    if end > len(buf):
        raise McapDataError(f'a string of {n} bytes runs past its record at byte {pos}')
    return bytes(buf[pos + 4:end]).decode('utf-8'), end


def _decompressor(name: str):
    if name == '':
        return None
    if name == 'zstd':
        import zstandard

        return lambda data, size: zstandard.ZstdDecompressor().decompress(
            data, max_output_size=size)
    if name == 'lz4':
        import lz4.frame

        return lambda data, size: lz4.frame.decompress(data)
    raise McapLayoutError(f'unsupported chunk compression {name!r}')


def _crc32():
    try:
        from isal import isal_zlib  # same checksum as zlib, several times faster

        return isal_zlib.crc32
    except ImportError:
        import zlib

        return zlib.crc32


class IndexedMcap:
    """An MCAP file with a summary section, mapped read-only.

    Attributes:
        path: the file; ``channels``: channel id -> topic; ``chunks``: ``ChunkEntry`` in file
            order.

    Raises:
        McapLayoutError: see the class of that name (nothing has been read; use a reader that
            does not need the index).
    """

    def __init__(self, path):
        self.path = Path(path)
        with open(self.path, 'rb') as stream:
            size = os.fstat(stream.fileno()).st_size
            if size < 2 * len(MAGIC) + FOOTER_SIZE:
                raise McapLayoutError('too short for an MCAP file with a footer')
            self._map = mmap.mmap(stream.fileno(), 0, access=mmap.ACCESS_READ)
        try:
            self.channels, self.chunks = self._read_summary()
            self._decompress = {c.compression: _decompressor(c.compression)
                                for c in self.chunks}
        except BaseException:
            self._map.close()
            raise
        self._crc32 = _crc32()

    def _read_summary(self):
        buf = self._map
        size = len(buf)
        if buf[:len(MAGIC)] != MAGIC or buf[size - len(MAGIC):] != MAGIC:
            raise McapLayoutError('no MCAP magic at both ends')
        footer = size - len(MAGIC) - FOOTER_SIZE
        op, length = _RECORD.unpack_from(buf, footer)
        if op != OP_FOOTER or length != FOOTER_SIZE - 9:
            raise McapLayoutError('no footer record before the closing magic')
        (summary,) = _U64.unpack_from(buf, footer + 9)
        if not len(MAGIC) < summary < footer:
            raise McapLayoutError('no summary section')
        channels: Dict[int, str] = {}
        chunks: List[ChunkEntry] = []
        pos = summary
        try:
            while pos < footer:
                op, length = _RECORD.unpack_from(buf, pos)
                body, pos = pos + 9, pos + 9 + length
                if op == OP_SUMMARY_OFFSET or pos > footer:
                    break
                if op == OP_CHANNEL:
                    (cid,) = _U16.unpack_from(buf, body)
                    channels[cid], _ = _string(buf, body + 4)
                elif op == OP_CHUNK_INDEX:
                    chunks.append(self._chunk_entry(buf, body))
        except (struct.error, UnicodeDecodeError, McapDataError) as exc:
            raise McapLayoutError(f'unreadable summary section ({exc})') from None
        if not chunks:
            raise McapLayoutError('no chunk index in the summary')
        chunks.sort(key=lambda c: c.offset)
        for before, after in zip(chunks, chunks[1:]):
            if after.start_ns < before.end_ns:
                raise McapLayoutError('chunks overlap in time (messages need merging)')
        return channels, chunks

    @staticmethod
    def _chunk_entry(buf, pos: int) -> ChunkEntry:
        start, end, offset, length = _CHUNK_INDEX_HEAD.unpack_from(buf, pos)
        pos += _CHUNK_INDEX_HEAD.size
        (map_bytes,) = _U32.unpack_from(buf, pos)
        ids = frozenset(_U16.unpack_from(buf, pos + 4 + k)[0] for k in range(0, map_bytes, 10))
        pos += 4 + map_bytes + 8  # the map, then message_index_length
        compression, pos = _string(buf, pos)
        compressed, uncompressed = struct.unpack_from('<QQ', buf, pos)
        return ChunkEntry(start, end, offset, length, ids, compression, compressed,
                          uncompressed)

    @property
    def buffer(self) -> mmap.mmap:
        """The read-only map of the whole file (the blocks' views point into it)."""
        return self._map

    def _records(self, chunk: ChunkEntry):
        """The chunk's records, decompressed and checked (a view into the map if stored)."""
        buf = self._map
        where = f'chunk at byte {chunk.offset} of {self.path.name}'
        if chunk.offset + chunk.length > len(buf):
            raise McapDataError(f'{where} runs past the end of the file')
        op, length = _RECORD.unpack_from(buf, chunk.offset)
        if op != OP_CHUNK or 9 + length != chunk.length:
            raise McapDataError(f'{where}: the chunk index points at no chunk record')
        body = chunk.offset + 9
        _, _, size, crc = _CHUNK_HEAD.unpack_from(buf, body)
        compression, pos = _string(buf, body + _CHUNK_HEAD.size)
        (stored,) = _U64.unpack_from(buf, pos)
        pos += 8
        if compression != chunk.compression or pos + stored > chunk.offset + chunk.length:
            raise McapDataError(f'{where} does not match its index entry')
        view = memoryview(buf)[pos:pos + stored]
        decompress = self._decompress[compression]
        if decompress is not None:
            try:
                view = memoryview(decompress(view, size))
            except Exception as exc:
                raise McapDataError(f'{where}: {compression} data unreadable ({exc})') from None
        if len(view) != size:
            raise McapDataError(f'{where} holds {len(view)} bytes, its header says {size}')
        if crc and self._crc32(view) != crc:
            raise McapDataError(f'{where}: checksum mismatch')
        return view

    def blocks(self, topics: Optional[Sequence[str]] = None) -> Iterator[MessageBlock]:
        """A ``MessageBlock`` per chunk holding messages of ``topics`` (None: all).

        Raises:
            McapDataError: at the first corrupt chunk or record (blocks before it were
                yielded whole).
        """
        wanted = {cid: topic for cid, topic in self.channels.items()
                  if topics is None or topic in topics}
        ids = frozenset(wanted)
        unpack_record, unpack_message = _RECORD.unpack_from, _MESSAGE.unpack_from
        for chunk in self.chunks:
            if not ids or (chunk.channels and not chunk.channels & ids):
                continue  # the chunk's message index lists none of the wanted channels
            records = self._records(chunk)
            block = MessageBlock()
            topic_of, logs, datas = block.topics, block.log_ns, block.data
            start, end, n, pos = chunk.start_ns, chunk.end_ns, len(records), 0
            try:
                while pos < n:
                    op, length = unpack_record(records, pos)
                    body, pos = pos + 9, pos + 9 + length
                    if pos > n:
                        raise McapDataError(f'a record runs past its chunk (byte {body - 9} '
                                            f'of the chunk at byte {chunk.offset})')
                    if op != OP_MESSAGE:
                        continue
                    if length < 22:
                        raise McapDataError(f'a message record of {length} bytes in the '
                                            f'chunk at byte {chunk.offset}')
                    cid, _, log_ns, _ = unpack_message(records, body)
                    topic = wanted.get(cid)
                    if topic is not None and start <= log_ns <= end:
                        topic_of.append(topic)
                        logs.append(log_ns)
                        datas.append(records[body + 22:pos])
            except struct.error as exc:
                raise McapDataError(f'a record cut short in the chunk at byte {chunk.offset} '
                                    f'({exc})') from None
            if any(a > b for a, b in zip(logs, logs[1:])):
                order = sorted(range(len(logs)), key=logs.__getitem__)  # stable: ties keep order
                block.topics = [topic_of[i] for i in order]
                block.log_ns = [logs[i] for i in order]
                block.data = [datas[i] for i in order]
            if block.topics:
                yield block

    def close(self) -> None:
        try:
            self._map.close()
        except BufferError:  # views still held by the caller: the map closes when they go
            pass

    def __enter__(self) -> 'IndexedMcap':
        return self

    def __exit__(self, *exc) -> None:
        self.close()
