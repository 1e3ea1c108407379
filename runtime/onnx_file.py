"""One question about an ONNX file that onnxruntime answers badly: does it keep weights outside?

A robot gets one model file.  onnxruntime, handed the bytes of a model whose initializers live
in external data files, fails with a multi-line C++ message about an empty model path; this
reader walks the protobuf wire format (varints and length-delimited fields) of ``ModelProto``
and counts the tensors whose data is outside the file (``TensorProto.data_location`` field
14 == EXTERNAL, or a non-empty ``external_data`` field 13), so the runtime can say so in one
line.  Everything else (metadata, inputs, outputs) the runtime reads from onnxruntime itself.
The runtime installs onnxruntime but not the ``onnx`` package, hence no ``onnx`` import.

Field numbers are from onnx.proto (ModelProto: ir_version 1, graph 7; GraphProto:
initializer 5, node 1, sparse_initializer 15; NodeProto: attribute 5; AttributeProto: t 5,
g 6, tensors 10, graphs 11; TensorProto: external_data 13, data_location 14).
"""

from __future__ import annotations

__all__ = ["OnnxFileError", "external_tensor_count"]


class OnnxFileError(ValueError):
    """The bytes are not a well-formed ONNX ModelProto."""


def _varint(buf: memoryview, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= len(buf):
            raise OnnxFileError("truncated varint")
        byte = buf[pos]
        pos += 1
        result |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return result, pos
        shift += 7
        if shift > 63:
            raise OnnxFileError("varint too long")


def _fields(buf: memoryview):
    """Yield (field_number, wire_type, value) where value is an int or a memoryview."""
    pos = 0
    end = len(buf)
    while pos < end:
        key, pos = _varint(buf, pos)
        number, wire = key >> 3, key & 7
        if number == 0:
            raise OnnxFileError("field number 0")
        if wire == 0:
            value, pos = _varint(buf, pos)
        elif wire == 1:
            if pos + 8 > end:
                raise OnnxFileError("truncated 64-bit field")
            value, pos = int.from_bytes(buf[pos : pos + 8], "little"), pos + 8
        elif wire == 2:
            length, pos = _varint(buf, pos)
            if pos + length > end:
                raise OnnxFileError("truncated length-delimited field")
            value, pos = buf[pos : pos + length], pos + length
        elif wire == 5:
            if pos + 4 > end:
                raise OnnxFileError("truncated 32-bit field")
            value, pos = int.from_bytes(buf[pos : pos + 4], "little"), pos + 4
        else:
            raise OnnxFileError(f"unsupported wire type {wire}")
        yield number, wire, value


def _tensor_is_external(buf: memoryview) -> bool:
    for number, wire, value in _fields(buf):
        if number == 14 and wire == 0 and value == 1:
            return True
        if number == 13 and wire == 2:
            return True
    return False


def _count_external_in_graph(buf: memoryview, depth: int = 0) -> int:
    if depth > 16:
        raise OnnxFileError("graphs nested too deep")
    count = 0
    for number, wire, value in _fields(buf):
        if wire != 2:
            continue
        if number == 5 and _tensor_is_external(value):  # initializer
            count += 1
        elif number == 15:  # sparse_initializer: values (1) and indices (2) are tensors
            count += sum(_tensor_is_external(v) for n, w, v in _fields(value) if w == 2 and n in (1, 2))
        elif number == 1:  # node -> attributes may hold tensors or subgraphs
            for n, w, attr in _fields(value):
                if n != 5 or w != 2:
                    continue
                for an, aw, av in _fields(attr):
                    if aw != 2:
                        continue
                    if an in (5, 10) and _tensor_is_external(av):
                        count += 1
                    elif an in (6, 11):
                        count += _count_external_in_graph(av, depth + 1)
    return count


def external_tensor_count(data: bytes) -> int:
    """How many tensors of a ModelProto keep their data outside the file; OnnxFileError if not one."""
    if len(data) < 8:
        raise OnnxFileError(f"only {len(data)} bytes")
    ir_version = 0
    graphs = 0
    external = 0
    for number, wire, value in _fields(memoryview(data)):
        if number == 1 and wire == 0:
            ir_version = value
        elif number == 7 and wire == 2:
            graphs += 1
            external += _count_external_in_graph(value)
    if not graphs or ir_version <= 0:
        raise OnnxFileError("no graph or IR version: not an ONNX model")
    return external
