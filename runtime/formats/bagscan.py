"""Reading a bag that ``rosbags`` cannot open whole: cut short (a robot that lost power, a copy that
stopped) or still being written (``rosbag record`` writes the index last, ``ros2 bag record`` the
``metadata.yaml`` last, an MCAP file its summary last). The records are read in file order up to the
first one that is incomplete; ``stopped`` then says where, and what was read before.

* ROS 1 (format 2.0): connection and message records, bare or inside chunks (none, bz2, lz4);
* ROS 2 SQLite: the ``topics`` and ``messages`` tables of each ``.db3`` (SQLite itself keeps a
  database consistent while it is written);
* ROS 2 MCAP: schema, channel and message records, bare or inside chunks (none, zstd, lz4).

Message types come from the definitions stored in the bag (ROS 1, MCAP) or from ROS 2 Humble's.
"""

from __future__ import annotations

import bz2
import sqlite3
import struct
from pathlib import Path


class BagError(ValueError):
    """A bag, topic, frame or pose specification that cannot be used (one line, no traceback)."""


_ROS1_MAGIC = b"#ROSBAG V2.0\n"
_MCAP_MAGIC = b"\x89MCAP0\r\n"


class _Cut(Exception):
    """The file ends inside a record."""


class BagScan:
    def __init__(self, path: Path, kind: str, store):
        self.path, self.kind = Path(path), kind
        self.default_store = store
        self.stopped = ""
        self._topics: dict[str, str] | None = None
        from rosbags.typesys import Stores, get_typestore

        self.store = get_typestore(Stores.ROS2_HUMBLE) if kind != "ros1" else get_typestore(Stores.EMPTY)
        self._registered: set[str] = set()

    # --- the public part ------------------------------------------------------------------------
    def topics(self) -> dict[str, str]:
        if self._topics is None:
            self._topics = {}
            for _ in self.messages(None):
                pass
            if not self._topics:
                raise BagError(f"{self.stopped or 'no topic found'}")
        return dict(self._topics)

    def messages(self, wanted: set[str] | None):
        """Yield (topic, msgtype, log time ns, raw bytes) of the wanted topics (None: none, topics only)."""
        self.stopped = ""
        if self.kind == "ros1":
            yield from self._ros1(wanted)
        elif self._mcap_files():
            for file in self._mcap_files():
                yield from self._mcap(file, wanted)
        else:
            yield from self._sqlite(wanted)

    def _register(self, msgtype: str, definition: str, fmt: str = "msg") -> None:
        if msgtype in self._registered or not definition:
            return
        from rosbags.typesys import get_types_from_idl, get_types_from_msg

        try:
            types = get_types_from_msg(definition, msgtype) if fmt == "msg" else get_types_from_idl(definition)
            self.store.register(types)
        except Exception as error:  # a definition rosbags cannot parse: keep the default type, if any
            if self.kind == "ros1":
                raise BagError(f"{self.path}: cannot parse the definition of {msgtype} ({error})") from None
        self._registered.add(msgtype)

    def deserialize(self, raw: bytes, msgtype: str):
        return self.store.deserialize_ros1(raw, msgtype) if self.kind == "ros1" else self.store.deserialize_cdr(raw, msgtype)

    # --- ROS 1 ----------------------------------------------------------------------------------
    def _ros1(self, wanted):
        from rosbags.typesys.msg import normalize_msgtype

        size = self.path.stat().st_size
        connections: dict[int, tuple[str, str]] = {}
        count, last = 0, None
        with open(self.path, "rb") as handle:
            if handle.read(len(_ROS1_MAGIC)) != _ROS1_MAGIC:
                raise BagError(f"{self.path}: not a ROS 1 bag (format 2.0)")
            offset = len(_ROS1_MAGIC)
            cut = False
            while offset < size and not cut:
                try:
                    header, data, offset = _ros1_record(handle, offset, size)
                except _Cut as error:
                    if not error.args or error.args[0].get("compression", b"none") != b"none":
                        break
                    # An uncompressed chunk cut short (or still being written): its complete records count.
                    (header, data), cut = error.args, True
                op = header.get("op", b"\x00")[0]
                if op == 0x05:  # chunk
                    compression = header.get("compression", b"none").decode()
                    try:
                        records = _ros1_decompress(data, compression)
                    except Exception:  # a chunk being written or cut: its data is incomplete
                        break
                    inner = list(_ros1_chunk_records(records))
                else:
                    inner = [(header, data)]
                for record_header, record_data in inner:
                    record_op = record_header.get("op", b"\x00")[0]
                    if record_op == 0x07:
                        fields = _ros1_fields(record_data)
                        msgtype = normalize_msgtype(fields.get("type", b"").decode())
                        topic = record_header.get("topic", fields.get("topic", b"")).decode()
                        connections[struct.unpack("<I", record_header["conn"])[0]] = (topic, msgtype)
                        self._register(msgtype, fields.get("message_definition", b"").decode())
                        if self._topics is not None:
                            self._topics.setdefault(topic, msgtype)
                    elif record_op == 0x02 and wanted:
                        conn = struct.unpack("<I", record_header["conn"])[0]
                        if conn in connections and connections[conn][0] in wanted:
                            sec, nsec = struct.unpack("<II", record_header["time"])
                            last = sec * 1_000_000_000 + nsec
                            count += 1
                            yield connections[conn][0], connections[conn][1], last, record_data
        self._stop_note(offset, size, count, last)

    def _stop_note(self, offset: int, size: int, count: int, last) -> None:
        if offset < size:
            when = f", the last at {last / 1e9:.3f} s" if last is not None else ""
            self.stopped = (
                f"the bag stops in the record at byte {offset} of {size} (cut short or still being written): "
                f"read {count} messages of the topics asked for{when}"
            )
        elif self.kind == "ros1" or self._mcap_files():
            self.stopped = f"the bag has no index or summary (cut short or still being written): read all {count} messages, to byte {size}"

    # --- ROS 2 SQLite ---------------------------------------------------------------------------
    def _db3_files(self) -> list[Path]:
        if self.path.is_file():
            return [self.path]
        return sorted(self.path.glob("*.db3"))

    def _mcap_files(self) -> list[Path]:
        if self.path.is_file():
            return [self.path] if self.path.suffix == ".mcap" else []
        return sorted(self.path.glob("*.mcap"))

    def _sqlite(self, wanted):
        files = self._db3_files()
        if not files:
            raise BagError(f"{self.path}: no metadata.yaml, .db3 or .mcap file: not a ROS 2 bag")
        count = 0
        for file in files:
            try:
                connection = sqlite3.connect(f"file:{file}?mode=ro", uri=True)
                try:
                    topics = {row[0]: (row[1], row[2]) for row in connection.execute("SELECT id, name, type FROM topics")}
                    if self._topics is not None:
                        for name, msgtype in topics.values():
                            self._topics.setdefault(name, msgtype)
                    ids = [i for i, (name, _) in topics.items() if wanted and name in wanted]
                    if ids:
                        marks = ",".join("?" * len(ids))
                        query = f"SELECT topic_id, timestamp, data FROM messages WHERE topic_id IN ({marks}) ORDER BY timestamp"
                        for topic_id, stamp, data in connection.execute(query, ids):
                            count += 1
                            yield topics[topic_id][0], topics[topic_id][1], int(stamp), bytes(data)
                finally:
                    connection.close()
            except sqlite3.DatabaseError as error:
                self.stopped = f"{file.name}: SQLite cannot read further ({error}); read {count} messages before"
                return
        self.stopped = (
            f"the bag has no metadata.yaml (still being written, or cut short): read {count} messages from {len(files)} .db3 file(s)"
        )

    # --- ROS 2 MCAP -----------------------------------------------------------------------------
    def _mcap(self, file: Path, wanted):
        size = file.stat().st_size
        schemas: dict[int, tuple[str, str, str]] = {}
        channels: dict[int, tuple[str, str]] = {}
        count, last, offset, stop = 0, None, len(_MCAP_MAGIC), False
        with open(file, "rb") as handle:
            if handle.read(len(_MCAP_MAGIC)) != _MCAP_MAGIC:
                raise BagError(f"{file}: not an MCAP file")
            data = handle.read()
        records = _mcap_records(data, 0)
        cut = False
        while not cut:
            try:
                opcode, body, end = next(records)
                offset = len(_MCAP_MAGIC) + end
            except StopIteration:
                break
            except _Cut as error:
                if not error.args or error.args[0] != 0x06:
                    break
                # A chunk cut short (or still being written): its complete records count, if uncompressed.
                opcode, body, cut = 0x06, error.args[1], True
            inner = [(opcode, body)]
            if opcode == 0x06:  # chunk
                try:
                    inner = list(_mcap_inner(_mcap_chunk(body, partial=cut)))
                except Exception:  # a compressed chunk cut short cannot be decompressed
                    break
            for op, content in inner:
                if op == 0x03:
                    schema_id = struct.unpack_from("<H", content)[0]
                    name, at = _mcap_string(content, 2)
                    encoding, at = _mcap_string(content, at)
                    length = struct.unpack_from("<I", content, at)[0]
                    schemas[schema_id] = (name, encoding, bytes(content[at + 4 : at + 4 + length]).decode(errors="replace"))
                    if encoding == "ros2msg":
                        self._register(name, schemas[schema_id][2])
                elif op == 0x04:
                    channel_id, schema_id = struct.unpack_from("<HH", content)
                    topic, _ = _mcap_string(content, 4)
                    msgtype = schemas.get(schema_id, ("", "", ""))[0]
                    channels[channel_id] = (topic, msgtype)
                    if self._topics is not None:
                        self._topics.setdefault(topic, msgtype)
                elif op == 0x05 and wanted:
                    channel_id, _, log_time, _ = struct.unpack_from("<HIQQ", content)
                    if channel_id in channels and channels[channel_id][0] in wanted:
                        count += 1
                        last = log_time
                        yield channels[channel_id][0], channels[channel_id][1], log_time, bytes(content[22:])
                elif op in (0x02, 0x0F):  # footer, data end: the file is whole after all
                    stop = True
            if stop:
                break
        self._stop_note(size if stop else offset, size, count, last)


# --- record layouts ------------------------------------------------------------------------------
def _ros1_fields(block: bytes) -> dict[str, bytes]:
    fields, at = {}, 0
    while at + 4 <= len(block):
        (length,) = struct.unpack_from("<I", block, at)
        entry = block[at + 4 : at + 4 + length]
        at += 4 + length
        name, _, value = entry.partition(b"=")
        fields[name.decode(errors="replace")] = value
    return fields


def _ros1_record(handle, offset: int, size: int):
    handle.seek(offset)
    head = handle.read(4)
    if len(head) < 4:
        raise _Cut
    (header_length,) = struct.unpack("<I", head)
    header = handle.read(header_length)
    length_bytes = handle.read(4)
    if len(header) < header_length or len(length_bytes) < 4:
        raise _Cut
    (data_length,) = struct.unpack("<I", length_bytes)
    data = handle.read(data_length)
    if len(data) < data_length:
        fields = _ros1_fields(header)
        raise _Cut(fields, data) if fields.get("op", b"\x00")[0] == 0x05 else _Cut
    return _ros1_fields(header), data, offset + 8 + header_length + data_length


def _ros1_decompress(data: bytes, compression: str) -> bytes:
    if compression == "none":
        return data
    if compression == "bz2":
        return bz2.decompress(data)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(data)
    raise BagError(f"ROS 1 chunk compression {compression!r} is not supported")


def _ros1_chunk_records(block: bytes):
    """The records of a chunk's data, up to the last complete one."""
    at = 0
    while at + 4 <= len(block):
        (header_length,) = struct.unpack_from("<I", block, at)
        if at + 8 + header_length > len(block):
            return
        header = block[at + 4 : at + 4 + header_length]
        (data_length,) = struct.unpack_from("<I", block, at + 4 + header_length)
        start = at + 8 + header_length
        if start + data_length > len(block):
            return
        yield _ros1_fields(header), block[start : start + data_length]
        at = start + data_length


def _mcap_records(data: bytes, at: int):
    while at < len(data):
        if at + 9 > len(data):
            raise _Cut
        opcode = data[at]
        (length,) = struct.unpack_from("<Q", data, at + 1)
        end = at + 9 + length
        if end > len(data):
            raise _Cut(opcode, memoryview(data)[at + 9 :])
        yield opcode, memoryview(data)[at + 9 : end], end
        at = end


def _mcap_inner(records: bytes):
    """A chunk's records, up to the last complete one."""
    try:
        for opcode, body, _ in _mcap_records(records, 0):
            yield opcode, body
    except _Cut:
        return


def _mcap_string(content, at: int) -> tuple[str, int]:
    (length,) = struct.unpack_from("<I", content, at)
    return bytes(content[at + 4 : at + 4 + length]).decode(errors="replace"), at + 4 + length


def _mcap_chunk(body, partial: bool = False) -> bytes:
    _, _, uncompressed_size, _ = struct.unpack_from("<QQQI", body)
    compression, at = _mcap_string(body, 28)
    (length,) = struct.unpack_from("<Q", body, at)
    records = bytes(body[at + 8 : at + 8 + length])
    if len(records) < length and not (partial and compression == ""):
        raise _Cut
    if compression == "":
        return records
    if compression == "zstd":
        try:
            from compression import zstd  # Python 3.14
        except ImportError:
            from backports import zstd
        return zstd.decompress(records)
    if compression == "lz4":
        import lz4.frame

        return lz4.frame.decompress(records)
    raise BagError(f"MCAP chunk compression {compression!r} is not supported")
