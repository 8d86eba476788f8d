"""ROS 2 MCAP bags without rclpy: write (recorder, import), read, info, crash recovery.

Files are standard ROS 2 MCAP, as rosbag2's `mcap` storage plugin writes them: profile `ros2`, schemas
`ros2msg` (the .msg text with its dependencies, rosbag2's concatenation), messages `cdr`, channel
metadata `offered_qos_profiles` (+ `topic_type_hash` where known), and on a clean close a `rosbag2`
metadata record holding rosbag2's `serialized_metadata` YAML. Our own metadata records: `bldc`.

Crash safety (docs/recording.md): a chunk is closed and handed to the OS when it reaches
`chunk_size` bytes or `flush_interval_s` after it was opened, whichever comes first; a killed process
loses at most the open chunk (page cache survives SIGKILL; `fsync_interval_s` bounds a power loss).
`recover()` rebuilds a closed file from every complete record of a truncated one.
"""

from __future__ import annotations

import errno
import fnmatch
import io
import json
import os
import struct
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

DEFAULT_CHUNK_SIZE = 1 << 20          # bytes: a chunk is closed when it grows past this ...
DEFAULT_FLUSH_INTERVAL_S = 0.2        # ... or this long after its first message, whichever first
DEFAULT_FSYNC_INTERVAL_S = 5.0        # fsync to disk this often (power-loss bound); 0 = never
PROFILE, SCHEMA_ENCODING, MESSAGE_ENCODING = "ros2", "ros2msg", "cdr"
MAGIC = b"\x89MCAP0\r\n"
INFINITE = {"sec": 9223372036, "nsec": 854775807}  # rosbag2's spelling of an infinite duration


class BagError(ValueError):
    """A bag that cannot be written or read; the message names the file and what to do."""


def _os_error(path, exc: OSError, doing: str) -> BagError:
    why = {errno.ENOSPC: "disk full", errno.EDQUOT: "disk quota exceeded", errno.EACCES: "permission denied",
           errno.EROFS: "read-only file system", errno.ENOENT: "no such directory",
           errno.ENOTDIR: "a parent is not a directory", errno.EEXIST: "file exists (not overwriting)"}
    reason = why.get(exc.errno, exc.strerror or str(exc))
    hint = ""
    if doing == "writing":
        hint = f"; everything up to the last completed chunk is recoverable: bldc bag recover {path}"
    elif exc.errno == errno.EEXIST:
        hint = "; choose another name or remove it"
    return BagError(f"{path}: {reason} while {doing}{hint}")


# --- schemas -------------------------------------------------------------------------------------

_TYPESTORE = None


def typestore():
    """The rosbags type store of ROS 2 Jazzy (+ types loaded from .msg files of installed packages)."""
    global _TYPESTORE
    if _TYPESTORE is None:
        from rosbags.typesys import Stores, get_typestore

        _TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
    return _TYPESTORE


def _share_dirs() -> list[Path]:
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p] + [sys.prefix]
    return [Path(p) / "share" for p in prefixes]


def _load_msg_file(type_name: str) -> bool:
    """Register a type the store lacks from <prefix>/share/<pkg>/msg/<Name>.msg (custom messages)."""
    from rosbags.typesys import get_types_from_msg

    pkg, _, name = type_name.split("/")
    for share in _share_dirs():
        f = share / pkg / "msg" / f"{name}.msg"
        if f.exists():
            typestore().register(get_types_from_msg(f.read_text(), type_name))
            return True
    return False


def message_definition(type_name: str) -> str:
    """ros2msg schema text of a type with its dependencies, as rosbag2 writes it into MCAP."""
    ts = typestore()
    for _ in range(50):  # load missing dependencies one by one
        try:
            return ts.generate_msgdef(type_name, ros_version=2)[0]
        except KeyError as exc:
            missing = str(exc.args[0]) if exc.args else type_name
            missing = missing if missing.count("/") == 2 else type_name
            if not _load_msg_file(missing):
                raise BagError(f"no message definition for {missing!r} (not in the Jazzy type store, no "
                               f"share/<pkg>/msg/*.msg found)") from None
    raise BagError(f"cannot resolve the message definition of {type_name!r}")


def type_hash(type_name: str) -> str:
    """RIHS01 type hash from share/<pkg>/msg/<Name>.json (rosbag2 Jazzy's topic_type_hash), '' if unknown."""
    pkg, _, name = type_name.split("/")
    for share in _share_dirs():
        f = share / pkg / "msg" / f"{name}.json"
        if f.exists():
            try:
                for h in json.loads(f.read_text()).get("type_hashes", []):
                    if h.get("type_name") == type_name:
                        return h.get("hash_string", "")
            except (OSError, ValueError):
                return ""
    return ""


def qos_profiles(qos: dict | None) -> list[dict]:
    """rosbag2 (metadata version 9) offered_qos_profiles for a QoS given as plain data (topics.QOS)."""
    q = qos or {"reliability": "reliable", "history": "keep_last", "depth": 10, "durability": "volatile"}
    return [{"history": q["history"], "depth": int(q["depth"]), "reliability": q["reliability"],
             "durability": q["durability"], "deadline": dict(INFINITE), "lifespan": dict(INFINITE),
             "liveliness": "automatic", "liveliness_lease_duration": dict(INFINITE),
             "avoid_ros_namespace_conventions": False}]


def _yaml(obj) -> str:
    import yaml

    return yaml.safe_dump(obj, default_flow_style=False, sort_keys=False).strip()


def qos_for_topic(topic: str) -> dict | None:
    """The contract QoS (bldc_core.topics.QOS) of a topic, None for topics outside the contract."""
    from bldc_core import topics

    if topic == topics.SAMPLES:
        return topics.QOS["samples"]
    if topic.startswith(topics.ESTIMATE_PREFIX):
        return topics.QOS["estimate"]
    if topic == topics.SPEED_REF:
        return topics.QOS["speed_ref"]
    if topic == topics.CLOCK:
        return topics.QOS["clock"]
    return None


# --- writing -------------------------------------------------------------------------------------

def _library() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return f"bldc_tools/{version('bldc_tools')} mcap-python/{version('mcap')}"
    except PackageNotFoundError:
        return "bldc_tools"


class BagWriter:
    """One MCAP file. `add_topic` then `write` raw CDR; `poll()` closes a chunk that is due; `close()`.

    Errors (unwritable path, disk full) raise BagError naming the file and the reason."""

    def __init__(self, path, chunk_size: int = DEFAULT_CHUNK_SIZE, flush_interval_s: float = DEFAULT_FLUSH_INTERVAL_S,
                 compression: str = "zstd", fsync_interval_s: float = DEFAULT_FSYNC_INTERVAL_S, overwrite: bool = False):
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE, "": CompressionType.NONE}
        if compression not in comp:
            raise ValueError(f"compression must be zstd, lz4 or none, got {compression!r}")
        if chunk_size < 1024:
            raise ValueError(f"chunk_size must be >= 1024 bytes, got {chunk_size}")
        if flush_interval_s < 0:
            raise ValueError(f"flush_interval_s must be >= 0 s, got {flush_interval_s}")
        try:
            if self.path.parent and not self.path.parent.exists():
                self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = open(self.path, "wb" if overwrite else "xb")
        except OSError as exc:
            raise _os_error(self.path, exc, "creating the bag") from None
        self.compression = "" if compression == "none" else compression
        self.flush_interval_s, self.fsync_interval_s = float(flush_interval_s), float(fsync_interval_s)
        self._w = Writer(self._file, chunk_size=chunk_size, compression=comp[compression])
        self._schemas: dict[str, int] = {}
        self.topics: dict[str, dict] = {}   # topic -> {id, type, count, qos}
        self._by_id: dict[int, dict] = {}
        self.message_count = 0
        self.t_min = self.t_max = None
        self._chunk_open_at = None
        self._last_fsync = time.monotonic()
        self.chunks_flushed = 0
        self.closed = False
        self._guard(lambda: self._w.start(profile=PROFILE, library=_library()))
        self._guard(self._file.flush)

    def _guard(self, fn):
        try:
            return fn()
        except OSError as exc:
            raise _os_error(self.path, exc, "writing") from None

    def add_topic(self, topic: str, type_name: str, qos: dict | None = None) -> int:
        """Register a topic (type like 'sensor_msgs/msg/JointState'); returns the channel id."""
        if topic in self.topics:
            return self.topics[topic]["id"]
        if type_name not in self._schemas:
            text = message_definition(type_name)
            self._schemas[type_name] = self._guard(lambda: self._w.register_schema(type_name, SCHEMA_ENCODING, text.encode()))
        profiles = qos_profiles(qos if qos is not None else qos_for_topic(topic))
        meta = {"offered_qos_profiles": _yaml(profiles)}
        h = type_hash(type_name)
        if h:
            meta["topic_type_hash"] = h
        cid = self._guard(lambda: self._w.register_channel(topic, MESSAGE_ENCODING, self._schemas[type_name], meta))
        entry = {"id": cid, "type": type_name, "count": 0, "qos": profiles, "hash": h}
        self.topics[topic] = entry
        self._by_id[cid] = entry
        return cid

    def write(self, channel_id: int, log_time_ns: int, data: bytes, publish_time_ns: int | None = None) -> None:
        entry = self._by_id[channel_id]
        entry["count"] += 1
        self.message_count += 1
        self.t_min = log_time_ns if self.t_min is None else min(self.t_min, log_time_ns)
        self.t_max = log_time_ns if self.t_max is None else max(self.t_max, log_time_ns)
        if self._chunk_open_at is None:
            self._chunk_open_at = time.monotonic()
        self._guard(lambda: self._w.add_message(channel_id, log_time_ns, data,
                                                log_time_ns if publish_time_ns is None else publish_time_ns,
                                                sequence=entry["count"]))

    def poll(self, now: float | None = None) -> bool:
        """Close the open chunk if it is older than flush_interval_s (call it often); True if flushed."""
        if self._chunk_open_at is None:
            return False
        now = time.monotonic() if now is None else now
        if now - self._chunk_open_at < self.flush_interval_s:
            return False
        self.flush()
        if self.fsync_interval_s > 0 and now - self._last_fsync >= self.fsync_interval_s:
            self._guard(lambda: os.fsync(self._file.fileno()))
            self._last_fsync = now
        return True

    def flush(self) -> None:
        """Close the chunk in progress and hand everything to the OS."""
        self._guard(self._w.flush)
        self._chunk_open_at = None
        self.chunks_flushed += 1

    def add_metadata(self, name: str, data: dict) -> None:
        """An MCAP metadata record (string -> string); non-strings are JSON-encoded."""
        clean = {str(k): (v if isinstance(v, str) else json.dumps(v)) for k, v in data.items()}
        self._guard(lambda: self._w.add_metadata(name, clean))
        self._guard(self._file.flush)

    def rosbag2_metadata(self) -> dict:
        start = self.t_min or 0
        dur = (self.t_max - self.t_min) if self.t_min is not None else 0
        return {
            "version": 9, "storage_identifier": "mcap", "relative_file_paths": [self.path.name],
            "duration": {"nanoseconds": dur}, "starting_time": {"nanoseconds_since_epoch": start},
            "message_count": self.message_count,
            "topics_with_message_count": [
                {"topic_metadata": {"name": t, "type": e["type"], "serialization_format": MESSAGE_ENCODING,
                                    "offered_qos_profiles": e["qos"], "type_description_hash": e["hash"]},
                 "message_count": e["count"]} for t, e in self.topics.items()],
            "compression_format": "", "compression_mode": "",
            "files": [{"path": self.path.name, "starting_time": {"nanoseconds_since_epoch": start},
                       "duration": {"nanoseconds": dur}, "message_count": self.message_count}],
            "custom_data": None, "ros_distro": "jazzy"}

    def close(self) -> None:
        """Finish: last chunk, rosbag2 metadata record, indexes, summary, footer; fsync."""
        if self.closed:
            return
        self.closed = True
        try:
            self._w.add_metadata("rosbag2", {"serialized_metadata": _yaml(self.rosbag2_metadata())})
            self._w.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
        except OSError as exc:
            raise _os_error(self.path, exc, "writing") from None
        finally:
            try:
                self._file.close()
            except OSError:
                pass

    def abort(self) -> None:
        """Close the file without a summary (what a crash leaves; `recover` repairs it)."""
        self.closed = True
        try:
            self._file.close()
        except OSError:
            pass

    def __enter__(self):
        return self

    def __exit__(self, exc_type, *_):
        if exc_type is None:
            self.close()
        else:
            self.abort()
        return False


# --- reading -------------------------------------------------------------------------------------

@dataclass
class BagMessage:
    topic: str
    type: str
    log_time_ns: int
    data: bytes
    publish_time_ns: int = 0


def bag_files(path) -> list[Path]:
    """The MCAP files of a bag: a .mcap file, or a rosbag2 directory (metadata.yaml, else *.mcap)."""
    p = Path(path)
    if p.is_file():
        return [p]
    if p.is_dir():
        meta = p / "metadata.yaml"
        if meta.exists():
            import yaml

            info = (yaml.safe_load(meta.read_text()) or {}).get("rosbag2_bagfile_information", {})
            if info.get("storage_identifier", "mcap") != "mcap":
                raise BagError(f"{p}: storage {info.get('storage_identifier')!r} is not supported; record with "
                               f"`ros2 bag record -s mcap` or convert with `ros2 bag convert`")
            if info.get("compression_mode"):
                raise BagError(f"{p}: rosbag2 file compression ({info.get('compression_mode')}) is not supported; "
                               f"decompress with `ros2 bag convert` (MCAP chunk compression is fine)")
            files = [p / f for f in info.get("relative_file_paths", [])]
            if files:
                return files
        files = sorted(p.glob("*.mcap"))
        if files:
            return files
        raise BagError(f"{p}: a directory without metadata.yaml or .mcap files")
    raise BagError(f"{p}: no such bag (a .mcap file or a rosbag2 directory)")


def _open_reader(f, path):
    from mcap.reader import SeekingReader

    size = os.fstat(f.fileno()).st_size
    f.seek(0)
    if size < 16 or f.read(8) != MAGIC:
        raise BagError(f"{path}: not an MCAP file (bad or missing magic)")
    f.seek(size - 8)
    if f.read(8) != MAGIC:
        raise BagError(f"{path}: not closed cleanly (no MCAP footer: recorder killed or disk full?); "
                       f"repair it with `bldc bag recover {path}`")
    f.seek(0)
    return SeekingReader(f)


def _match(topic: str, topics, exclude) -> bool:
    if topics and not any(fnmatch.fnmatchcase(topic, t) for t in topics):
        return False
    return not (exclude and any(fnmatch.fnmatchcase(topic, t) for t in exclude))


def iter_messages(path, topics=None, exclude=None) -> Iterator[BagMessage]:
    """All messages of a bag in log-time order (topics / exclude: glob patterns)."""
    for file in bag_files(path):
        with open(file, "rb") as f:
            reader = _open_reader(f, file)
            try:
                for schema, channel, msg in reader.iter_messages(log_time_order=True):
                    if _match(channel.topic, topics, exclude):
                        yield BagMessage(channel.topic, schema.name if schema else "", msg.log_time, msg.data,
                                         msg.publish_time)
            except BagError:
                raise
            except Exception as exc:  # noqa: BLE001 - mcap raises assorted errors on corrupt data
                raise BagError(f"{file}: unreadable ({type(exc).__name__}: {exc}); try `bldc bag recover {file}`") from None


def read_metadata(path) -> dict[str, dict[str, str]]:
    """MCAP metadata records by name ({'bldc': {...}, 'rosbag2': {...}}), later records update earlier."""
    out: dict[str, dict[str, str]] = {}
    for file in bag_files(path):
        with open(file, "rb") as f:
            for m in _open_reader(f, file).iter_metadata():
                out.setdefault(m.name, {}).update(m.metadata)
    return out


def info(path) -> dict:
    """Topics (type, count, rate), duration, start, metadata of a bag, from its summary."""
    topics: dict[str, dict] = {}
    t0 = t1 = None
    n = 0
    files = bag_files(path)
    for file in files:
        with open(file, "rb") as f:
            summary = _open_reader(f, file).get_summary()
        if summary is None or summary.statistics is None:
            raise BagError(f"{file}: no summary/statistics; `bldc bag recover {file}` rebuilds them")
        st = summary.statistics
        for cid, ch in summary.channels.items():
            sch = summary.schemas.get(ch.schema_id)
            e = topics.setdefault(ch.topic, {"type": sch.name if sch else "", "count": 0})
            e["count"] += st.channel_message_counts.get(cid, 0)
        if st.message_count:
            t0 = st.message_start_time if t0 is None else min(t0, st.message_start_time)
            t1 = st.message_end_time if t1 is None else max(t1, st.message_end_time)
        n += st.message_count
    dur = (t1 - t0) / 1e9 if t0 is not None else 0.0
    for e in topics.values():
        e["rate_hz"] = round(e["count"] / dur, 2) if dur > 0 else None
    meta = read_metadata(path)
    meta.pop("rosbag2", None)
    return {"path": str(path), "files": [str(f) for f in files], "messages": n, "duration_s": round(dur, 6),
            "start_ns": t0, "end_ns": t1, "topics": dict(sorted(topics.items())), "metadata": meta,
            "size_bytes": sum(f.stat().st_size for f in files)}


# --- recovery ------------------------------------------------------------------------------------

def recover(path, out=None, overwrite: bool = False) -> dict:
    """Rebuild a closed, indexed MCAP from every complete record of a truncated one (killed recorder,
    disk full). Stops at the first incomplete or corrupt record (chunk CRCs are checked). The output
    is `<name>.recovered.mcap` unless `out` is given; returns what was kept and dropped."""
    from mcap.records import Channel, Footer, Message, Metadata, Schema

    src = Path(path)
    dst = Path(out) if out else src.with_name(src.stem + ".recovered.mcap")
    if dst.resolve() == src.resolve():
        raise BagError(f"{dst}: recovering in place is not supported; give another --out")
    size = src.stat().st_size
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    counts: dict[str, int] = {}
    stop_reason, good_bytes, clean = "end of file", 0, False
    with open(src, "rb") as f:
        if f.read(8) != MAGIC:
            raise BagError(f"{src}: not an MCAP file (bad magic)")
        writer = None
        remap: dict[int, int] = {}
        meta_records = []
        try:
            writer = BagWriter(dst, overwrite=overwrite, fsync_interval_s=0, flush_interval_s=1e9)
            pos = 8
            while True:
                head = f.read(9)
                if len(head) < 9:
                    stop_reason = "end of file" if not head else "truncated record header"
                    break
                opcode, length = struct.unpack("<BQ", head)
                if pos + 9 + length > size:
                    stop_reason = f"truncated record (opcode 0x{opcode:02x}, {length} bytes, {size - pos - 9} present)"
                    break
                body = f.read(length)
                try:
                    records = _parse_record(head + body)
                except Exception as exc:  # noqa: BLE001 - corrupt record: keep what came before it
                    stop_reason = f"corrupt record at byte {pos} ({type(exc).__name__}: {exc})"
                    break
                pos += 9 + length
                for r in records:
                    if isinstance(r, Schema):
                        schemas[r.id] = r
                    elif isinstance(r, Channel):
                        channels[r.id] = r
                    elif isinstance(r, Message):
                        ch = channels.get(r.channel_id)
                        if ch is None:
                            continue
                        if r.channel_id not in remap:
                            sch = schemas.get(ch.schema_id)
                            name = sch.name if sch else ""
                            if name not in writer._schemas:
                                writer._schemas[name] = writer._w.register_schema(
                                    name, sch.encoding if sch else "", sch.data if sch else b"")
                            cid = writer._w.register_channel(ch.topic, ch.message_encoding, writer._schemas[name],
                                                             dict(ch.metadata))
                            entry = {"id": cid, "type": name, "count": 0, "hash": ch.metadata.get("topic_type_hash", ""),
                                     "qos": _qos_from_meta(ch.metadata)}
                            writer.topics[ch.topic] = entry
                            writer._by_id[cid] = entry
                            remap[r.channel_id] = cid
                        writer.write(remap[r.channel_id], r.log_time, r.data, r.publish_time)
                        counts[ch.topic] = counts.get(ch.topic, 0) + 1
                    elif isinstance(r, Metadata) and r.name != "rosbag2":
                        meta_records.append(r)
                    elif isinstance(r, Footer):
                        clean = True
                good_bytes = pos
                if clean:
                    stop_reason = "footer (the file was closed cleanly)"
                    break
            for m in meta_records:
                writer.add_metadata(m.name, dict(m.metadata))
            writer.add_metadata("bldc_recovery", {"source": str(src), "source_bytes": str(size),
                                                  "kept_bytes": str(good_bytes), "stopped_at": stop_reason})
            writer.close()
        except BaseException:
            if writer is not None and not writer.closed:
                writer.abort()
                dst.unlink(missing_ok=True)
            raise
    return {"source": str(src), "out": str(dst), "messages": sum(counts.values()), "topics": counts,
            "source_bytes": size, "kept_bytes": good_bytes, "dropped_bytes": size - good_bytes,
            "stopped_at": stop_reason, "was_clean": clean}


def _parse_record(raw: bytes) -> list:
    """The records of one complete MCAP record (a chunk yields its messages, CRC-checked)."""
    from mcap.exceptions import EndOfFile
    from mcap.stream_reader import StreamReader

    sr = StreamReader(io.BytesIO(raw), skip_magic=True, validate_crcs=True)
    out = []
    try:
        for r in sr.records:
            out.append(r)
    except EndOfFile:
        if sr._stream.count != len(raw):
            raise ValueError(f"record ends after {sr._stream.count} of {len(raw)} bytes") from None
    return out


def _qos_from_meta(meta: dict) -> list:
    import yaml

    try:
        q = yaml.safe_load(meta.get("offered_qos_profiles", "")) or []
        return q if isinstance(q, list) else []
    except yaml.YAMLError:
        return []


# --- decoding (rosbags: pure Python CDR) ---------------------------------------------------------

def decode(type_name: str, data: bytes):
    return typestore().deserialize_cdr(data, type_name)


def encode(type_name: str, msg) -> bytes:
    return bytes(typestore().serialize_cdr(msg, type_name))


def new_message(type_name: str, **fields):
    return typestore().types[type_name](**fields)
