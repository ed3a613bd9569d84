"""Reading rosbag2 / MCAP bags: one interface over rosbags and the ``mcap`` library.

A drive recorded with ``ros2 bag record`` (MCAP or sqlite3 storage) and a ``.db3`` file are read
with ``rosbags``; a bare ``.mcap`` file without ``metadata.yaml``, or a recording rosbags cannot
open (a recorder killed mid-write leaves no index or footer), is read record by record with the
``mcap`` library, which needs neither. Messages are decoded by rosbags from the message
definitions the bag carries (what the data was serialized with), else the ROS 2 Jazzy ones.

A bag that breaks off (truncated, corrupt) gives every message before the break: the source
keeps the failure in ``error`` and its readers keep what they read.
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, Iterator, List, Optional, Sequence, Tuple

LOG = logging.getLogger(__name__)


class BagReadError(RuntimeError):
    """A bag that could not be read to its end (truncated, corrupt, unreadable).

    Attributes:
        path: the file that failed; reason: what the reader said; messages_read: messages read
            before the failure; last_stamp_ns: log time of the last readable message (or None);
            frames_kept: frames yielded from the readable part.
    """

    def __init__(self, path, reason: str, messages_read: int = 0,
                 last_stamp_ns: Optional[int] = None, frames_kept: int = 0,
                 topic_counts: Optional[Dict[str, int]] = None):
        self.path = Path(path)
        self.reason = reason
        self.messages_read = messages_read
        self.last_stamp_ns = last_stamp_ns
        self.frames_kept = frames_kept
        self.topic_counts = dict(topic_counts or {})
        if messages_read:
            span = f' up to log time {last_stamp_ns / 1e9:.3f} s' if last_stamp_ns else ''
            counts = ', '.join(f'{t}: {n}' for t, n in sorted(self.topic_counts.items()))
            readable = f'read {messages_read} messages{span}' + (f' ({counts})' if counts else '')
        else:
            readable = 'no message could be read'
        super().__init__(f'{self.path}: bag is truncated or corrupt ({reason}); {readable}; '
                         f'{frames_kept} frames from the readable part were kept')


@dataclass
class RawMessage:
    """One serialized message: topic, type name, log time (ns) and CDR bytes."""

    topic: str
    msgtype: str
    log_ns: int
    data: bytes


class BagSource:
    """An opened bag: topic -> type map, raw message iteration in log order, and decoding.

    Use ``open_bag(path)``. ``messages`` stops at the first unreadable record and keeps the
    failure in ``error`` (a string) instead of raising, so callers keep what was read.
    """

    path: Path
    topics: Dict[str, str]
    message_count: Optional[int] = None
    error: Optional[str] = None

    def __init__(self):
        self.msgdefs: Dict[str, Tuple[str, str]] = {}  # msgtype -> (format 'msg'/'idl', text)
        self._stores: Dict[str, object] = {}  # msgtype -> the typestore that decodes it

    def messages(self, topics: Optional[Sequence[str]] = None) -> Iterator[RawMessage]:
        raise NotImplementedError

    def decode(self, msg: RawMessage):
        """The message as a rosbags object, by the bag's own definition of its type (what
        the data was serialized with), else by the ROS 2 Jazzy one."""
        store = self._stores.get(msg.msgtype)
        if store is None:
            store = self._stores[msg.msgtype] = _typestore_for(msg.msgtype,
                                                               self.msgdefs.get(msg.msgtype))
        return store.deserialize_cdr(msg.data, msg.msgtype)

    def close(self) -> None:
        pass

    def __enter__(self) -> 'BagSource':
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _typestore_for(msgtype: str, msgdef: Optional[Tuple[str, str]]):
    """A typestore holding ``msgtype`` as ``msgdef`` (``(format, text)`` of a rosbag2 message
    definition, parsed the way rosbags' AnyReader parses them) defines it, else (no or
    unparsable definition) the Jazzy store."""
    from rosbags.typesys import Stores, get_types_from_idl, get_types_from_msg, get_typestore

    if msgdef is not None:
        fmt, text = msgdef
        try:
            types: dict = {}
            if fmt == 'msg':
                types.update(get_types_from_msg(text, msgtype))
            else:
                sep = '=' * 80 + '\n'
                parts = ([p.split('\n', 1)[1] for p in text.split(sep)[1:]]
                         if text.startswith(f'{sep}IDL: ') else [text])
                for part in parts:
                    types.update(get_types_from_idl(part))
            store = get_typestore(Stores.EMPTY)
            store.register(types)
            return store
        except Exception as exc:  # a broken definition: the standard type may still fit
            LOG.debug('message definition of %s unusable (%s); using ROS 2 Jazzy', msgtype, exc)
    return get_typestore(Stores.ROS2_JAZZY)


class _RosbagsSource(BagSource):
    """rosbag2 directories (MCAP or sqlite3 storage) and ``.db3`` files through rosbags."""

    def __init__(self, path: Path):
        from rosbags.rosbag2 import Reader

        super().__init__()
        self.path = path
        self._reader = Reader(path)
        self._reader.open()
        self.topics = {t: info.msgtype for t, info in self._reader.topics.items()
                       if info.msgtype}
        self.message_count = self._reader.message_count
        for conn in self._reader.connections:
            fmt = getattr(conn.msgdef.format, 'name', '').lower()
            if fmt in ('msg', 'idl') and conn.msgdef.data:
                self.msgdefs.setdefault(conn.msgtype, (fmt, conn.msgdef.data))

    def messages(self, topics=None):
        conns = [c for c in self._reader.connections if topics is None or c.topic in topics]
        if not conns:
            return
        try:
            for conn, log_ns, data in self._reader.messages(connections=conns):
                yield RawMessage(conn.topic, conn.msgtype, log_ns, data)
        except Exception as exc:  # any storage failure: keep what was read
            self.error = f'{type(exc).__name__}: {exc}'

    def close(self):
        if self._reader is not None:
            self._reader.close()
            self._reader = None


class _McapStreamSource(BagSource):
    """MCAP files read record by record with the ``mcap`` library (no index or footer needed).

    Used for bare ``.mcap`` files and as the fallback for rosbag2 MCAP files whose summary is
    unreadable (a recorder killed mid-write).
    """

    def __init__(self, files: Sequence[Path], path: Path):
        super().__init__()
        self.path = path
        self.files = list(files)
        self.topics = self._scan_topics()

    def _scan_topics(self) -> Dict[str, str]:
        """Topics from each file's summary, or from a scan of its records where it has none
        (then ``message_count`` stays unknown)."""
        from mcap.reader import make_reader

        topics: Dict[str, str] = {}
        count: Optional[int] = 0
        for file in self.files:
            try:
                with open(file, 'rb') as stream:
                    summary = make_reader(stream).get_summary()
            except Exception:  # truncated: no summary
                summary = None
            if summary is not None:
                for channel in summary.channels.values():
                    schema = summary.schemas.get(channel.schema_id)
                    if schema is not None:
                        topics[channel.topic] = schema.name
                        self._remember_schema(schema)
                if count is not None and summary.statistics is not None:
                    count += summary.statistics.message_count
                continue
            count = None
            try:
                for schema, channel, _ in self._iter_file(file, None):
                    if schema is not None:
                        topics.setdefault(channel.topic, schema.name)
            except Exception as exc:
                LOG.debug('topic scan of %s stopped: %s', file, exc)
        self.message_count = count
        return topics

    def _remember_schema(self, schema) -> None:
        fmt = {'ros2msg': 'msg', 'ros2idl': 'idl'}.get(schema.encoding)
        if fmt and schema.name not in self.msgdefs:
            self.msgdefs[schema.name] = (fmt, schema.data.decode())

    @staticmethod
    def _iter_file(file: Path, topics):
        from mcap.reader import NonSeekingReader

        with open(file, 'rb') as stream:
            reader = NonSeekingReader(stream, validate_crcs=True)
            yield from reader.iter_messages(topics=topics, log_time_order=False)

    def messages(self, topics=None):
        wanted = None if topics is None else list(topics)
        for file in self.files:
            try:
                for schema, channel, message in self._iter_file(file, wanted):
                    if schema is None:
                        continue
                    self._remember_schema(schema)
                    yield RawMessage(channel.topic, schema.name, message.log_time,
                                     message.data)
            except Exception as exc:
                found = f'{file.name}: {_describe_mcap_error(exc)}'
                self.error = f'{self.error}; {found}' if self.error else found
                return


def _describe_mcap_error(exc: Exception) -> str:
    name = type(exc).__name__
    if name == 'EndOfFile':
        return 'the file ends in the middle of a record (truncated recording)'
    if 'CRC' in name:
        return f'checksum mismatch ({exc})'
    return f'{name}: {exc}' if str(exc) else name


def _storage_files(bag_dir: Path) -> List[Path]:
    try:
        import yaml

        meta = yaml.safe_load((bag_dir / 'metadata.yaml').read_text())
        names = meta['rosbag2_bagfile_information']['relative_file_paths']
        files = [bag_dir / Path(n).name for n in names]
        if all(f.exists() for f in files):
            return files
    except Exception:
        pass
    return sorted(bag_dir.glob('*.mcap'))


def open_bag(path) -> BagSource:
    """Open a rosbag2 directory, a ``.db3`` file or a (bare) ``.mcap`` file for reading.

    Raises:
        FileNotFoundError: when ``path`` does not exist.
        BagReadError: when nothing in it can be read (e.g. not a bag, or an empty file).
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f'bag not found: {path}')
    if path.is_file() and path.suffix == '.mcap':
        source = _McapStreamSource([path], path)
        if not source.topics:
            raise BagReadError(path, 'no readable MCAP channel records')
        return source
    if path.is_dir() and not (path / 'metadata.yaml').exists():
        files = sorted(path.glob('*.mcap'))
        if not files:
            raise BagReadError(path, 'a directory without metadata.yaml or .mcap files')
        return _McapStreamSource(files, path)
    try:
        return _RosbagsSource(path)
    except Exception as exc:
        reason = f'{type(exc).__name__}: {exc}'
    # A rosbag2 MCAP recording whose footer or index is missing is still readable in order.
    if path.is_dir():
        files = _storage_files(path)
        if files and all(f.suffix == '.mcap' for f in files):
            source = _McapStreamSource(files, path)
            if source.topics:
                # The index is unusable; say so even if the records all read back.
                source.error = f'index unreadable ({reason})'
                return source
    raise BagReadError(path, reason)
