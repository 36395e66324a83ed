"""MetaImage (``.mha`` / ``.mhd``) reading and writing, our own parser.

A MetaImage is text header lines ``Key = Value``, ending with ``ElementDataFile``,
then the binary voxels (``ElementDataFile = LOCAL``) or a detached ``.raw`` /
``.zraw`` file named by ``ElementDataFile``. PLUS sequence metafiles are MetaImages
with extra per-frame fields (``Seq_FrameNNNN_...``), which SimpleITK does not
expose; :mod:`dc2core.io.plus` interprets those.

Safety: the data size implied by ``DimSize`` x channels x element size is checked
against the bytes actually present *before* anything is allocated, and zlib
output is capped at that size, so a hostile header cannot trigger a huge allocation.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import FileFormatError

#: MetaIO element types -> numpy dtype (little-endian; byte order fixed up on read).
ELEMENT_TYPES = {
    "MET_CHAR": "i1", "MET_UCHAR": "u1", "MET_SHORT": "i2", "MET_USHORT": "u2",
    "MET_INT": "i4", "MET_UINT": "u4", "MET_LONG": "i4", "MET_ULONG": "u4",
    "MET_LONG_LONG": "i8", "MET_ULONG_LONG": "u8", "MET_FLOAT": "f4", "MET_DOUBLE": "f8",
}
_DTYPE_TO_MET = {"uint8": "MET_UCHAR", "int8": "MET_CHAR", "int16": "MET_SHORT", "uint16": "MET_USHORT",
                 "int32": "MET_INT", "uint32": "MET_UINT", "float32": "MET_FLOAT", "float64": "MET_DOUBLE"}

#: Longest header line we accept (a PLUS header line is < 300 characters).
MAX_LINE = 1 << 16
#: Largest header we accept (about 2 million per-frame lines).
MAX_HEADER = 256 << 20
#: zlib cannot expand data by more than about 1032:1.
ZLIB_MAX_RATIO = 1100


@dataclass(frozen=True)
class MetaHeader:
    """A parsed MetaImage header.

    Attributes:
        fields: ``Key -> Value`` strings in file order (keys are case-sensitive as written).
        data_offset: byte offset just after the ``ElementDataFile`` line.
        path: the header file.
    """

    fields: dict[str, str]
    data_offset: int
    path: Path
    _lower: dict[str, str] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        lower = {}
        for k, v in self.fields.items():
            if not k.startswith("Seq_Frame"):  # per-frame fields are read by exact name
                lower.setdefault(k.lower(), v)
        object.__setattr__(self, "_lower", lower)

    def get(self, key: str, default: str | None = None) -> str | None:
        """Value of ``key``; standard MetaIO keys are matched case-insensitively."""
        if key in self.fields:
            return self.fields[key]
        return self._lower.get(key.lower(), default)

    def flag(self, key: str, default: bool = False) -> bool:
        v = self.get(key)
        if v is None:
            return default
        return v.strip().lower() in ("true", "1", "yes")

    def _dim_sizes(self) -> tuple[tuple[int, ...], int | None]:
        """(DimSize without a ``vector`` entry, that entry's size or None), validated.

        PLUS (IGSIO's vtkIGSIOMetaImageSequenceIO) writes a ``Kinds`` field and reads ``DimSize`` by
        it, ignoring ``NDims``: colour frames get ``Kinds = vector domain domain list`` with
        ``DimSize = 3 W H T`` (the channel count first) while ``NDims`` stays 3, and a one-frame
        sequence gets ``NDims = 3`` with ``DimSize = W H``. When ``Kinds`` has one entry per
        ``DimSize`` value it is trusted as PLUS trusts it; otherwise ``NDims`` must match.
        """
        ndims_s = self.get("NDims")
        dim_s = self.get("DimSize")
        if dim_s is None:
            raise FileFormatError("MetaImage header has no DimSize", path=self.path)
        try:
            dims = [int(x) for x in dim_s.split()]
            ndims = int(ndims_s) if ndims_s is not None else len(dims)
        except ValueError as e:
            raise FileFormatError(f"DimSize / NDims are not integers: {dim_s!r}, {ndims_s!r}", path=self.path) from e
        kinds = [k.lower() for k in (self.get("Kinds") or "").split()]
        vector = None
        if kinds and len(kinds) == len(dims):
            vec = [i for i, k in enumerate(kinds) if k == "vector"]
            if len(vec) > 1 or (vec and vec[0] != 0):
                raise FileFormatError(f"Kinds {' '.join(kinds)!r}: expected at most one 'vector' (channel) entry, "
                                      "first", path=self.path)
            if vec:
                vector = dims.pop(0)
            ndims = len(dims)  # PLUS reads DimSize by Kinds and ignores NDims
        if len(dims) != ndims or not 1 <= ndims <= 4:
            raise FileFormatError(f"DimSize {dim_s!r} does not have NDims = {ndims} values (1-4)", path=self.path)
        if any(d < 0 for d in dims) or (vector is not None and vector < 1):
            raise FileFormatError(f"DimSize {dim_s!r} has a negative size", path=self.path)
        return tuple(dims), vector

    @property
    def dims(self) -> tuple[int, ...]:
        """``DimSize`` (fastest axis first: W, H, T), validated; a PLUS ``vector`` (channel) entry
        is not part of it (see :attr:`channels`)."""
        return self._dim_sizes()[0]

    @property
    def dtype(self) -> np.dtype:
        et = (self.get("ElementType") or "").strip().upper()
        if et not in ELEMENT_TYPES:
            raise FileFormatError(f"unknown ElementType {et or '(missing)'!r}; expected one of "
                                  f"{', '.join(ELEMENT_TYPES)}", path=self.path)
        msb = self.flag("BinaryDataByteOrderMSB") or self.flag("ElementByteOrderMSB")
        return np.dtype(ELEMENT_TYPES[et]).newbyteorder(">" if msb else "<")

    @property
    def channels(self) -> int:
        """``ElementNumberOfChannels`` (1-4); it must agree with a PLUS ``Kinds = vector ...`` entry
        of ``DimSize``, which gives the count when the field is missing."""
        vector = self._dim_sizes()[1]
        c_s = self.get("ElementNumberOfChannels")
        try:
            c = int(c_s) if c_s is not None else (vector or 1)
        except ValueError as e:
            raise FileFormatError("ElementNumberOfChannels is not an integer", path=self.path) from e
        if not 1 <= c <= 4:
            raise FileFormatError(f"ElementNumberOfChannels = {c}, expected 1-4", path=self.path)
        if vector is not None and vector != c:
            raise FileFormatError(f"DimSize gives {vector} channels (Kinds 'vector'), ElementNumberOfChannels = {c}",
                                  path=self.path)
        return c


def read_header(path: str | Path) -> MetaHeader:
    """Parse the text header of a MetaImage (stops at ``ElementDataFile``).

    Raises:
        FileFormatError: empty file, binary junk, a line that is not ``Key = Value``,
            no ``ElementDataFile``.
    """
    p = Path(path)
    fields: dict[str, str] = {}
    with open(p, "rb") as fh:
        n = 0
        while True:
            raw = fh.readline(MAX_LINE)
            if not raw:
                if n == 0:
                    raise FileFormatError("empty file", path=p)
                raise FileFormatError("MetaImage header ends without an ElementDataFile line (no data)", path=p)
            n += 1
            if len(raw) >= MAX_LINE and not raw.endswith(b"\n"):
                raise FileFormatError(f"header line {n} is longer than {MAX_LINE} bytes: not a MetaImage", path=p)
            if fh.tell() > MAX_HEADER:
                raise FileFormatError(f"MetaImage header is larger than {MAX_HEADER >> 20} MiB", path=p)
            if n == 1 and raw.startswith(b"\xef\xbb\xbf"):  # a UTF-8 BOM (a header edited in Windows Notepad)
                raw = raw[3:]
            try:  # UTF-8: PLUS and Slicer copy custom field values (device, node names) as they are
                line = raw.decode("utf-8").strip()
            except UnicodeDecodeError as e:
                raise FileFormatError(f"line {n} is not text: not a MetaImage header", path=p) from e
            if not line:
                continue
            key, sep, value = line.partition("=")
            if not sep or not key.strip():
                raise FileFormatError(f"line {n} is not 'Key = Value': {line[:60]!r}", path=p)
            key = key.strip()
            fields[key] = value.strip()
            if key.lower() == "elementdatafile":
                return MetaHeader(fields=fields, data_offset=fh.tell(), path=p)


def _data_source(h: MetaHeader) -> tuple[Path, int]:
    """(file holding the voxels, offset of the voxels in it)."""
    edf = h.get("ElementDataFile", "")
    if edf.upper() == "LOCAL":
        return h.path, h.data_offset
    if not edf:
        raise FileFormatError("ElementDataFile is empty: expected LOCAL or a data file name", path=h.path)
    data = h.path.parent / edf
    # ITK writes a name with spaces as it is ("ElementDataFile = my scan.raw"): a file that exists
    # is taken whole; a list (LIST) or a pattern ("slice%03d.raw 1 10 1") is not supported.
    if not data.is_file() and (edf.upper().split()[0] == "LIST" or "%" in edf):
        raise FileFormatError(f"ElementDataFile = {edf!r} (a file list or pattern) is not supported", path=h.path)
    if not data.is_file():
        raise FileFormatError(f"ElementDataFile {edf!r} not found beside the header ({data})", path=h.path)
    try:
        hs = int(h.get("HeaderSize", "0"))
    except ValueError as e:
        raise FileFormatError("HeaderSize is not an integer", path=h.path) from e
    return data, hs  # hs == -1: data at the end of the file


def read_array(h: MetaHeader) -> np.ndarray:
    """Read the voxels of a parsed header.

    Returns:
        An array of shape ``DimSize[::-1]`` (+ ``(C,)`` when there are C > 1 channels), so a
        (W, H, T) sequence comes back as (T, H, W) with rows = depth, columns = lateral.

    Raises:
        FileFormatError: unknown ElementType, ASCII data, missing data file, data shorter than
            DimSize needs, a CompressedData flag on data that is not zlib.
    """
    dims, dtype, ch = h.dims, h.dtype, h.channels
    if not h.flag("BinaryData", default=True):
        raise FileFormatError("BinaryData = False (ASCII voxels) is not supported", path=h.path)
    shape = tuple(reversed(dims)) + ((ch,) if ch > 1 else ())
    need = int(np.prod(dims, dtype=object)) * ch * dtype.itemsize
    src, offset = _data_source(h)
    size = src.stat().st_size
    if offset == -1:
        offset = max(size - need, 0)
    avail = max(size - offset, 0)
    what = f"DimSize {' '.join(map(str, dims))} of {h.get('ElementType')} x {ch} channel(s)"
    if need == 0:
        return np.zeros(shape, dtype=dtype.newbyteorder("="))
    if h.flag("CompressedData"):
        csize_s = h.get("CompressedDataSize")
        try:
            csize = int(csize_s) if csize_s is not None else avail
        except ValueError as e:
            raise FileFormatError(f"CompressedDataSize {csize_s!r} is not an integer", path=h.path) from e
        if csize <= 0 or csize > avail:
            raise FileFormatError(f"CompressedDataSize = {csize} but the file holds {avail} bytes of data "
                                  "(truncated?)", path=src)
        if need > ZLIB_MAX_RATIO * csize + 1024:
            raise FileFormatError(f"{what} needs {need} bytes, more than {csize} compressed bytes can hold",
                                  path=src)
        with open(src, "rb") as fh:
            fh.seek(offset)
            comp = fh.read(csize)
        dec = zlib.decompressobj()
        try:
            buf = dec.decompress(comp, need)
        except zlib.error as e:
            raise FileFormatError(f"CompressedData = True but the data is not zlib-compressed ({e})", path=src) from e
        if len(buf) < need:
            raise FileFormatError(f"{what} needs {need} bytes, the compressed data holds only {len(buf)} "
                                  "(truncated?)", path=src)
        arr = np.frombuffer(buf, dtype=dtype, count=need // dtype.itemsize)
    else:
        if avail < need:
            raise FileFormatError(f"{what} needs {need} bytes of data, the file holds only {avail} "
                                  "(truncated, or DimSize too large)", path=src)
        arr = np.fromfile(src, dtype=dtype, count=need // dtype.itemsize, offset=offset)
    return arr.reshape(shape).astype(dtype.newbyteorder("="), copy=False)


def encode_array(array: np.ndarray, *, compress: bool) -> tuple[dict[str, str], bytes]:
    """Header fields (ElementType, CompressedData, ...) and the bytes for a C-order array."""
    a = np.ascontiguousarray(array)
    name = a.dtype.newbyteorder("=").name
    if name not in _DTYPE_TO_MET:
        raise FileFormatError(f"cannot write arrays of dtype {a.dtype} as MetaImage")
    a = a.astype(a.dtype.newbyteorder("<"), copy=False)
    data = a.tobytes()
    fields = {"BinaryData": "True", "BinaryDataByteOrderMSB": "False"}
    if compress:
        data = zlib.compress(data, 1)
        fields["CompressedData"] = "True"
        fields["CompressedDataSize"] = str(len(data))
    else:
        fields["CompressedData"] = "False"
    fields["ElementType"] = _DTYPE_TO_MET[name]
    return fields, data


def write_metafile(path: str | Path, fields: dict[str, str], data: bytes) -> None:
    """Write ``fields`` (in order, ``ElementDataFile = LOCAL`` appended) then ``data`` to ``path``.

    Low level: the caller composes the fields (see :func:`encode_array`) and handles atomicity.
    """
    lines = [f"{k} = {v}" for k, v in fields.items() if k.lower() != "elementdatafile"]
    lines.append("ElementDataFile = LOCAL")
    with open(path, "wb") as fh:
        fh.write(("\n".join(lines) + "\n").encode("ascii"))
        fh.write(data)
