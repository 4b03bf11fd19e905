"""Message construction for two backends: rclpy message classes and a rosbags typestore.

The builders in this package never import rclpy. They create messages through a backend:

* ``RclpyBackend()`` (the default when ``backend=None``) imports the ``<pkg>.msg`` modules of
  ``ros-common-interfaces`` lazily (those import without ``rclpy.init``);
* ``RosbagsBackend(typestore)`` builds the dataclasses of a ``rosbags`` typestore, filling every
  field that the caller leaves out with its zero value (rosbags dataclasses have no defaults).

Primitive array fields may be given as ``bytes`` or numpy arrays; each backend converts them to
its native container (``array.array`` for rclpy sequences, numpy arrays for rosbags).
"""
import array
import importlib

import numpy as np

_PRIM_DTYPES = {
    'bool': np.bool_, 'byte': np.uint8, 'char': np.uint8, 'octet': np.uint8,
    'int8': np.int8, 'uint8': np.uint8, 'int16': np.int16, 'uint16': np.uint16,
    'int32': np.int32, 'uint32': np.uint32, 'int64': np.int64, 'uint64': np.uint64,
    'float32': np.float32, 'float64': np.float64, 'float': np.float32, 'double': np.float64,
    'int': np.int64,
}
_TYPECODES = {np.dtype(np.int8): 'b', np.dtype(np.uint8): 'B', np.dtype(np.int16): 'h',
              np.dtype(np.uint16): 'H', np.dtype(np.int32): 'i', np.dtype(np.uint32): 'I',
              np.dtype(np.int64): 'q', np.dtype(np.uint64): 'Q', np.dtype(np.float32): 'f',
              np.dtype(np.float64): 'd'}


def split_stamp(stamp_ns):
    """Return ``(sec, nanosec)`` of an integer nanosecond stamp (must be >= 0)."""
    stamp_ns = int(stamp_ns)
    if stamp_ns < 0:
        raise ValueError(f'stamp_ns must be >= 0, got {stamp_ns}')
    return stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000


def stamp_to_ns(stamp):
    """Nanoseconds of a ``builtin_interfaces/Time`` (rclpy or rosbags), unchecked."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def check_stamp_fields(sec: int, nsec: int) -> int:
    """Nanoseconds of ``(sec, nanosec)``; ValueError for 0, negative or nanosec >= 1e9."""
    if not 0 <= nsec < 1_000_000_000:
        raise ValueError(f'stamp nanosec {nsec} outside [0, 1e9)')
    t = sec * 1_000_000_000 + nsec
    if t < 0:
        raise ValueError(f'negative stamp {t}')
    if t == 0:
        raise ValueError('zero stamp (unset header)')
    return t


def header_stamp_ns(msg) -> int:
    """Return the checked header stamp of ``msg`` in ns (the one stamp conversion of inputs).

    ValueError when the header is missing or its stamp is zero, negative or unnormalised.
    """
    try:
        s = msg.header.stamp
        sec, nsec = int(s.sec), int(s.nanosec)
    except (AttributeError, TypeError, ValueError) as e:
        raise ValueError(f'message without a valid header stamp ({e})') from None
    return check_stamp_fields(sec, nsec)


class RclpyBackend:
    """Build messages with the rclpy (rosidl) Python classes."""

    name = 'rclpy'

    def __init__(self):
        self._cls = {}

    def cls(self, typename):
        """Return the message class of ``'pkg/msg/Name'``."""
        c = self._cls.get(typename)
        if c is None:
            pkg, _, name = typename.split('/')
            c = getattr(importlib.import_module(pkg + '.msg'), name)
            self._cls[typename] = c
        return c

    def new(self, typename, **fields):
        """Construct ``typename``; numpy / bytes values go to the matching container."""
        c = self.cls(typename)
        types = None
        for k, v in fields.items():
            if isinstance(v, (np.ndarray, bytes, bytearray, memoryview)):
                types = c.get_fields_and_field_types() if types is None else types
                t = types.get(k)
                if t is None:
                    raise ValueError(f'{typename} has no field {k!r}')
                fields[k] = self._prim(t, v)
        return c(**fields)

    @staticmethod
    def _prim(ftype, v):
        if ftype.startswith('sequence<'):
            base = ftype[len('sequence<'):].split(',')[0].rstrip('>')
            dt = np.dtype(_PRIM_DTYPES[base])
            if isinstance(v, (bytes, bytearray, memoryview)):
                if dt == np.uint8:
                    return bytes(v)
                v = np.frombuffer(v, dt)
            v = np.ascontiguousarray(v, dtype=dt)
            return array.array(_TYPECODES[dt], v.tobytes())
        base = ftype.split('[')[0]
        if '[' not in ftype and base in ('byte', 'octet', 'uint8', 'int8'):
            # a scalar byte field: rosidl wants bytes of length 1 (or an int for uint8)
            if isinstance(v, (bytes, bytearray, memoryview)):
                v = bytes(v)
                if len(v) != 1:
                    raise ValueError(f'scalar {ftype} field needs 1 byte, got {len(v)}')
                return v if base in ('byte', 'octet') else v[0]
            return v
        if isinstance(v, (bytes, bytearray, memoryview)):
            return np.frombuffer(v, _PRIM_DTYPES[base]).copy()
        return np.asarray(v, dtype=_PRIM_DTYPES[base])

    def header(self, frame_id, stamp_ns):
        """Build a ``std_msgs/Header``."""
        sec, nsec = split_stamp(stamp_ns)
        return self.new('std_msgs/msg/Header', frame_id=str(frame_id),
                        stamp=self.new('builtin_interfaces/msg/Time', sec=sec, nanosec=nsec))


class RosbagsBackend:
    """Build messages with the dataclasses of a ``rosbags`` typestore."""

    name = 'rosbags'

    def __init__(self, typestore):
        self.typestore = typestore

    def cls(self, typename):
        """Return the dataclass of ``'pkg/msg/Name'``."""
        try:
            return self.typestore.types[typename]
        except KeyError:
            raise ValueError(f'type {typename!r} is not in the rosbags typestore') from None

    def _default(self, desc):
        kind, arg = desc
        kind = int(kind)
        if kind == 1:  # BASE
            base = arg[0]
            if base == 'string' or base == 'wstring':
                return ''
            if base == 'bool':
                return False
            return 0.0 if base.startswith('float') else 0
        if kind == 2:  # NAME
            return self.new(arg)
        sub, n = arg
        if int(sub[0]) == 1 and sub[1][0] not in ('string', 'wstring'):
            dt = _PRIM_DTYPES[sub[1][0]]
            return np.zeros(n if kind == 3 else 0, dtype=dt)
        return [self._default(sub) for _ in range(n if kind == 3 else 0)]

    def new(self, typename, **fields):
        """Construct ``typename``, zero-filling missing fields."""
        c = self.cls(typename)
        _, fdefs = self.typestore.fielddefs[typename]
        out = {}
        for fname, desc in fdefs:
            if fname in fields:
                v = fields.pop(fname)
                kind = int(desc[0])
                if kind in (3, 4) and int(desc[1][0][0]) == 1 and \
                        isinstance(v, (np.ndarray, bytes, bytearray, memoryview, list, tuple)):
                    base = desc[1][0][1][0]
                    if base not in ('string', 'wstring'):
                        dt = _PRIM_DTYPES[base]
                        if isinstance(v, (bytes, bytearray, memoryview)):
                            v = np.frombuffer(v, dt)
                        else:
                            v = np.asarray(v, dtype=dt)
                out[fname] = v
            else:
                out[fname] = self._default(desc)
        if fields:
            raise ValueError(f'{typename} has no field(s) {sorted(fields)}')
        return c(**out)

    def header(self, frame_id, stamp_ns):
        """Build a ``std_msgs/Header``."""
        sec, nsec = split_stamp(stamp_ns)
        return self.new('std_msgs/msg/Header', frame_id=str(frame_id),
                        stamp=self.new('builtin_interfaces/msg/Time', sec=sec, nanosec=nsec))


_DEFAULT = None


def get_backend(backend=None):
    """Resolve ``backend``: ``None`` (rclpy classes), a backend, or a rosbags typestore."""
    global _DEFAULT
    if backend is None:
        if _DEFAULT is None:
            _DEFAULT = RclpyBackend()
        return _DEFAULT
    if isinstance(backend, (RclpyBackend, RosbagsBackend)):
        return backend
    if hasattr(backend, 'types') and hasattr(backend, 'fielddefs'):
        return RosbagsBackend(backend)
    if isinstance(backend, str) and backend == 'rclpy':
        return get_backend(None)
    raise ValueError(f'unknown message backend {backend!r}: pass None, "rclpy", a backend or a '
                     'rosbags typestore')
