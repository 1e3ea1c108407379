"""C99 text from the network's arrays and the contract: ``swarm_policy.h``, ``swarm_policy.c``, ``Makefile``.

The hand-written C lives in ``templates/`` (package data); this module fills in what varies:

* every field of the :class:`~runtime.contract.Contract` as a ``SWARM_*`` macro or a const
  array (a field the generator does not know how to write stops the export, so a new field
  cannot be left out), the layout offsets from :meth:`Contract.feature_slices`, the action
  enum from :class:`~runtime.contract.Action`, and the few derived doubles the Python
  computes (the reading span, ...) from the Python's own expressions;
* the weights as ``static const`` arrays, transposed to [input][output] (float32 printed with
  9 significant digits, which round-trips every float32), or int8 with one float32 scale per
  output channel;
* one accumulate function per matrix shape with the sizes as literals (and one that takes the
  input weights once for all window steps), so the compiler vectorises them without runtime checks.
"""

from __future__ import annotations

import dataclasses
import math
import re
from dataclasses import dataclass
from importlib import resources
from string import Template

import numpy as np

import runtime
from runtime.contract import CONTRACT_V1, Action, Contract
from runtime.errors import ConfigError
from runtime.policy_c import identity_string
from runtime.policy_c_manifest import HEADER_NAME, LIBRARY_NAME, MAKEFILE_NAME, SOURCE_NAME
from export.c99.network import LstmQNetworkWeights, QuantizedMatrix, QuantizedNetwork, weights_digest
from export.c99.toolchain import HOST_CFLAGS, LIBRARY_FLAGS, M4F_CFLAGS, STRICT_CFLAGS

__all__ = ["GeneratedPolicy", "generate_policy", "SEEN_SLACK_M"]

#: the slack runtime/contract.py adds to range_max_m before it calls a quantised distance "seen"
#: (``quantised <= range_max_m + 1e-9``); an expression in its code, not a contract field
SEEN_SLACK_M = 1e-9
_VALUES_PER_LINE = 8
_SAFE_NAME = re.compile(r"^[A-Za-z0-9_.\-]+$")


@dataclass(frozen=True)
class GeneratedPolicy:
    """The generated files (name -> text) and what identifies them."""

    files: dict[str, str]
    weights_format: str
    weights_sha256: str
    weights_bytes: int
    identity: str


def _template(name: str) -> Template:
    return Template(resources.files("export.c99").joinpath("templates", name).read_text(encoding="utf-8"))


def _comment_safe(text: str) -> str:
    return text.replace("*/", "* /").replace("\n", " ")


def _c_float(value: float) -> str:
    """A float32 literal that parses back to exactly ``value`` (9 significant digits)."""
    if not math.isfinite(value):
        raise ConfigError(f"cannot write the non-finite number {value} into C")
    text = "%.9g" % float(np.float32(value))
    if not any(ch in text for ch in ".eE"):
        text += ".0"
    return text + "f"


def _c_double(value: float) -> str:
    """A double literal that parses back to exactly ``value`` (Python's repr round-trips)."""
    if not math.isfinite(value):
        raise ConfigError(f"cannot write the non-finite number {value} into C")
    text = repr(float(value))
    return text if any(ch in text for ch in ".eE") else text + ".0"


# ---- the contract --------------------------------------------------------------------------------------
def _macro_name(field: str) -> str:
    return "SWARM_CONTRACT_VERSION" if field == "version" else "SWARM_" + field.upper()


def _contract_parts(contract: Contract) -> tuple[str, str, str]:
    """(#defines, extern declarations, definitions) for every contract field."""
    defines: list[str] = []
    declarations: list[str] = []
    definitions: list[str] = []
    for field in dataclasses.fields(contract):
        value = getattr(contract, field.name)
        name = _macro_name(field.name)
        if isinstance(value, bool):
            raise ConfigError(f"the C generator has no form for the boolean contract field {field.name}")
        if isinstance(value, int):
            defines.append(f"#define {name} {value}")
        elif isinstance(value, float):
            defines.append(f"#define {name} {_c_double(value)}")
        elif isinstance(value, str):
            defines.append(f'#define {name} "{_c_string(value)}"')
        elif isinstance(value, tuple):
            decl, definition = _c_table(f"swarm_{field.name}", value, field.name)
            declarations.append(decl)
            definitions.append(definition)
        else:
            raise ConfigError(f"the C generator has no form for the contract field {field.name} ({type(value).__name__})")
    wheels = tuple(contract.wheel_speeds_mps(a) for a in range(contract.n_actions))
    decl, definition = _c_table("swarm_action_wheel_mps", wheels, "action_wheel_mps")
    declarations.append("/* per action: (left, right) wheel surface speed in m/s (Contract.wheel_speeds_mps) */\n" + decl)
    definitions.append(definition)
    return "\n".join(defines) + "\n", "\n".join(declarations), "\n".join(definitions)


def _c_string(text: str) -> str:
    if any(ch in text for ch in '"\\\n') or not text.isascii():
        raise ConfigError(f"cannot write {text!r} as a C string (quotes, backslashes, newlines, non-ASCII)")
    return text


def _c_table(name: str, value: tuple, field: str) -> tuple[str, str]:
    """A tuple of numbers, of equal-length number tuples, or of strings, as a const C array."""
    if all(isinstance(v, str) for v in value):
        items = ", ".join(f'"{_c_string(v)}"' for v in value)
        return (f"extern const char *const {name}[{len(value)}];",
                f"const char *const {name}[{len(value)}] = {{{items}}};")
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
        items = ", ".join(_c_double(v) for v in value)
        return f"extern const double {name}[{len(value)}];", f"const double {name}[{len(value)}] = {{{items}}};"
    if all(isinstance(v, tuple) for v in value) and len({len(v) for v in value}) == 1:
        width = len(value[0])
        rows = ", ".join("{" + ", ".join(_c_double(x) for x in row) + "}" for row in value)
        return (f"extern const double {name}[{len(value)}][{width}];",
                f"const double {name}[{len(value)}][{width}] = {{{rows}}};")
    raise ConfigError(f"the C generator has no form for the contract field {field} ({value!r})")


def _layout_defines(contract: Contract) -> str:
    lines = [f"#define SWARM_FEATURES {contract.features_per_step}",
             f"#define SWARM_NEIGHBOUR_BLOCK {contract.neighbour_block}"]
    for part, where in contract.feature_slices().items():
        lines.append(f"#define SWARM_OFFSET_{part.upper()} {where.start}")
    return "\n".join(lines) + "\n"


def _action_enum(contract: Contract) -> str:
    members = sorted((value, name) for name, value in vars(Action).items() if name.isupper() and isinstance(value, int))
    if [value for value, _ in members] != list(range(contract.n_actions)):
        raise ConfigError(f"runtime.contract.Action names actions {[v for v, _ in members]}; the contract has "
                          f"{contract.n_actions}")
    lines = ["enum swarm_action {"]
    for value, name in members:
        v, w = contract.action_table[value]
        comma = "," if value + 1 < len(members) else ""
        lines.append(f"    SWARM_ACTION_{name} = {value}{comma}  /* {_comment_safe(contract.action_names[value])}: "
                     f"{v:g} m/s, {w:g} rad/s */")
    lines.append("};")
    return "\n".join(lines)


def _derived_defines(contract: Contract) -> str:
    derived = {
        "SWARM__READING_SPAN_M": contract.range_max_m - contract.range_min_m,
        "SWARM__SEEN_LIMIT_M": contract.range_max_m + SEEN_SLACK_M,
        "SWARM__PI": math.pi,
        "SWARM__TWO_PI": 2.0 * math.pi,
    }
    return "\n".join(f"#define {name} {_c_double(value)}" for name, value in derived.items())


# ---- the weights ---------------------------------------------------------------------------------------
def _array_text(name: str, array: np.ndarray) -> str:
    flat = np.ascontiguousarray(array).reshape(-1)
    if array.dtype == np.int8:
        c_type, values = "int8_t", [str(int(v)) for v in flat]
    else:
        c_type, values = "float", [_c_float(v) for v in flat.astype(np.float32)]
    size = " * ".join(str(d) for d in array.shape)
    lines = [", ".join(values[i:i + _VALUES_PER_LINE]) for i in range(0, len(values), _VALUES_PER_LINE)]
    body = ",\n    ".join(lines)
    return f"static const {c_type} {name}[{size}] = {{\n    {body}\n}};\n"


def _tensors(network: LstmQNetworkWeights | QuantizedNetwork) -> list[tuple[str, np.ndarray]]:
    """The arrays the C embeds, in order (names are their C identifiers), transposed to [input][output]."""
    def matrix(prefix: str, weight: np.ndarray | QuantizedMatrix) -> list[tuple[str, np.ndarray]]:
        if isinstance(weight, QuantizedMatrix):
            return [(f"{prefix}_w_q", np.ascontiguousarray(weight.q.T)), (f"{prefix}_scale", weight.scale)]
        return [(f"{prefix}_w_t", np.ascontiguousarray(weight.T, dtype=np.float32))]

    if isinstance(network, QuantizedNetwork):
        lstm = [*matrix("swarm__lstm_ih", network.ih), *matrix("swarm__lstm_hh", network.hh)]
        layers = network.head
    else:
        lstm = [*matrix("swarm__lstm_ih", network.weight_ih), *matrix("swarm__lstm_hh", network.weight_hh)]
        layers = tuple((layer.weight, layer.bias, layer.relu) for layer in network.head)
    out = [*lstm, ("swarm__lstm_bias", network.bias)]
    for index, (weight, bias, _) in enumerate(layers):
        out += [*matrix(f"swarm__head{index}", weight), (f"swarm__head{index}_bias", bias)]
    return out


# ---- the network code ----------------------------------------------------------------------------------
_BLOCK = 4  # inputs per pass over the outputs (see the accumulate comment in swarm_policy.c.in)


def _kernel_names(fmt: str) -> tuple[str, str, str]:
    """(name infix, weight C type, product expression) of the accumulate kernels."""
    if fmt == "int8":
        return "i8_", "int8_t", "(float){w}"
    return "", "float", "{w}"


def _accumulate(n_in: int, n_out: int, fmt: str) -> str:
    """``y[n_out] += W^T x`` for one input vector, four inputs per pass, then the remainder."""
    infix, w_type, cast = _kernel_names(fmt)
    block = " + ".join(f"{cast.format(w=f'c{j}[o]')} * x[i + {j}]" for j in range(_BLOCK))
    cols = ", ".join(f"*c{j} = w_t + (i + {j}) * {n_out}" for j in range(_BLOCK))
    return f"""static void swarm__acc_{infix}{n_in}x{n_out}(float *restrict y, const {w_type} *restrict w_t, const float *restrict x)
{{
    int i, o;
    for (i = 0; i + {_BLOCK} <= {n_in}; i += {_BLOCK}) {{
        const {w_type} {cols};
        for (o = 0; o < {n_out}; ++o) {{
            y[o] = y[o] + {block};
        }}
    }}
    for (; i < {n_in}; ++i) {{
        const {w_type} *col = w_t + i * {n_out};
        for (o = 0; o < {n_out}; ++o) {{
            y[o] += {cast.format(w='col[o]')} * x[i];
        }}
    }}
}}
"""


def _accumulate_steps(n_in: int, n_out: int, fmt: str) -> str:
    """``y[t] += W^T x[t]`` for every window step in one pass over W (each weight is loaded once)."""
    infix, w_type, cast = _kernel_names(fmt)
    loads = ", ".join(f"w{j} = {cast.format(w=f'c{j}[o]')}" for j in range(_BLOCK))
    block = " + ".join(f"w{j} * x[t][i + {j}]" for j in range(_BLOCK))
    cols = ", ".join(f"*c{j} = w_t + (i + {j}) * {n_out}" for j in range(_BLOCK))
    return f"""static void swarm__acc_steps_{infix}{n_in}x{n_out}(float y[SWARM_HISTORY_K][{n_out}], const {w_type} *restrict w_t,
                                  const float x[SWARM_HISTORY_K][{n_in}])
{{
    int i, o, t;
    for (i = 0; i + {_BLOCK} <= {n_in}; i += {_BLOCK}) {{
        const {w_type} {cols};
        for (o = 0; o < {n_out}; ++o) {{
            const float {loads};
            for (t = 0; t < SWARM_HISTORY_K; ++t) {{
                y[t][o] = y[t][o] + {block};
            }}
        }}
    }}
    for (; i < {n_in}; ++i) {{
        const {w_type} *col = w_t + i * {n_out};
        for (o = 0; o < {n_out}; ++o) {{
            const float w = {cast.format(w='col[o]')};
            for (t = 0; t < SWARM_HISTORY_K; ++t) {{
                y[t][o] += w * x[t][i];
            }}
        }}
    }}
}}
"""


def _gate_functions(weights: LstmQNetworkWeights, fmt: str) -> str:
    """``swarm__gates_from_inputs`` (bias + W_ih x for every step) and ``swarm__gates_add_hidden`` (+ W_hh h)."""
    f, h, g = weights.input_features, weights.lstm_units, 4 * weights.lstm_units
    inputs = ("static void swarm__gates_from_inputs(const float obs[SWARM_HISTORY_K][SWARM_FEATURES], "
              "float gates[SWARM_HISTORY_K][SWARM__GATES])\n{\n    int k, t;\n")
    hidden = "static void swarm__gates_add_hidden(float g[SWARM__GATES], const float h[SWARM__LSTM_UNITS])\n{\n"
    if fmt == "float32":
        return inputs + f"""    for (t = 0; t < SWARM_HISTORY_K; ++t) {{
        for (k = 0; k < SWARM__GATES; ++k) {{
            gates[t][k] = swarm__lstm_bias[k];
        }}
    }}
    swarm__acc_steps_{f}x{g}(gates, swarm__lstm_ih_w_t, obs);
}}

""" + hidden + f"""    swarm__acc_{h}x{g}(g, swarm__lstm_hh_w_t, h);
}}

"""
    return inputs + f"""    for (t = 0; t < SWARM_HISTORY_K; ++t) {{
        for (k = 0; k < SWARM__GATES; ++k) {{
            gates[t][k] = 0.0f;
        }}
    }}
    swarm__acc_steps_i8_{f}x{g}(gates, swarm__lstm_ih_w_q, obs);
    for (t = 0; t < SWARM_HISTORY_K; ++t) {{
        for (k = 0; k < SWARM__GATES; ++k) {{
            gates[t][k] = swarm__lstm_bias[k] + swarm__lstm_ih_scale[k] * gates[t][k];
        }}
    }}
}}

""" + hidden + f"""    float acc[SWARM__GATES];
    int k;
    for (k = 0; k < SWARM__GATES; ++k) {{
        acc[k] = 0.0f;
    }}
    swarm__acc_i8_{h}x{g}(acc, swarm__lstm_hh_w_q, h);
    for (k = 0; k < SWARM__GATES; ++k) {{
        g[k] += swarm__lstm_hh_scale[k] * acc[k];
    }}
}}

"""


def _dense(index: int, n_in: int, n_out: int, relu: bool, fmt: str) -> str:
    clamp = "\n        if (y[o] < 0.0f) {\n            y[o] = 0.0f; /* ReLU */\n        }" if relu else ""
    head = f"static void swarm__dense_{index}(const float x[{n_in}], float y[{n_out}])\n{{\n"
    if fmt == "float32":
        tail = (f"    for (o = 0; o < {n_out}; ++o) {{{clamp}\n    }}\n" if relu else "")
        return head + f"""    int o;
    for (o = 0; o < {n_out}; ++o) {{
        y[o] = swarm__head{index}_bias[o];
    }}
    swarm__acc_{n_in}x{n_out}(y, swarm__head{index}_w_t, x);
{tail}}}

"""
    return head + f"""    float acc[{n_out}];
    int o;
    for (o = 0; o < {n_out}; ++o) {{
        acc[o] = 0.0f;
    }}
    swarm__acc_i8_{n_in}x{n_out}(acc, swarm__head{index}_w_q, x);
    for (o = 0; o < {n_out}; ++o) {{
        y[o] = swarm__head{index}_bias[o] + swarm__head{index}_scale[o] * acc[o];{clamp}
    }}
}}

"""


def _head_body(weights: LstmQNetworkWeights) -> str:
    lines = [f"    float x{i + 1}[{layer.weight.shape[0]}];" for i, layer in enumerate(weights.head[:-1])]
    for i in range(len(weights.head)):
        target = "q" if i == len(weights.head) - 1 else f"x{i + 1}"
        lines.append(f"    swarm__dense_{i}(x{i}, {target});")
    return "\n".join(lines) + "\n"


def _network_code(weights: LstmQNetworkWeights, fmt: str) -> dict[str, str]:
    gates = 4 * weights.lstm_units
    shapes = [(weights.lstm_units, gates)] + [(layer.weight.shape[1], layer.weight.shape[0]) for layer in weights.head]
    unique = list(dict.fromkeys(shapes))
    dense = "".join(_dense(i, layer.weight.shape[1], layer.weight.shape[0], layer.relu, fmt)
                    for i, layer in enumerate(weights.head))
    kernels = [_accumulate_steps(weights.input_features, gates, fmt)]
    kernels += [_accumulate(n_in, n_out, fmt) for n_in, n_out in unique]
    return {
        "accumulate_functions": "\n".join(kernels),
        "gate_functions": _gate_functions(weights, fmt),
        "dense_functions": dense,
        "head_body": _head_body(weights),
    }


# ---- the files -----------------------------------------------------------------------------------------
def generate_policy(network: LstmQNetworkWeights | QuantizedNetwork, *, task: str, source_name: str,
                    contract: Contract = CONTRACT_V1) -> GeneratedPolicy:
    """Every generated file's text: float32 weights for a network, int8 for a :class:`QuantizedNetwork`."""
    if not _SAFE_NAME.match(task):
        raise ConfigError(f"task name {task!r} cannot be written into C (letters, digits, _ . - only)")
    fmt = "int8" if isinstance(network, QuantizedNetwork) else "float32"
    weights = network.source if isinstance(network, QuantizedNetwork) else network
    weights.check_against(contract)
    tensors = _tensors(network)
    digest = weights_digest(tensors)
    identity = identity_string(contract.version, contract.fingerprint(), task, fmt, digest)
    defines, declarations, definitions = _contract_parts(contract)
    head_sizes = " -> ".join(str(layer.weight.shape[0]) for layer in weights.head[:-1])
    common = {
        "toolkit_version": runtime.__version__,
        "source_name": _comment_safe(source_name),
        "task": task,
        "contract_version": contract.version,
        "contract_fingerprint": contract.fingerprint(),
        "weights_format": fmt,
        "weights_sha256": digest,
    }
    header = _template("swarm_policy.h.in").substitute(
        common, contract_defines=defines, layout_defines=_layout_defines(contract), action_enum=_action_enum(contract),
        array_declarations=declarations,
    )
    source = _template("swarm_policy.c.in").substitute(
        common, lstm_units=weights.lstm_units, input_features=weights.input_features, history_k=weights.history_k,
        n_actions=weights.n_actions,
        head_description=f"Linear layers {head_sizes} with ReLU" if head_sizes else "one Linear layer",
        weights_note=" (one float32 scale per output channel, float32 accumulation)" if fmt == "int8" else "",
        derived_defines=_derived_defines(contract), array_definitions=definitions,
        weight_arrays="\n".join(_array_text(name, array) for name, array in tensors),
        identity=identity, **_network_code(weights, fmt),
    )
    makefile = _template("Makefile.in").substitute(
        toolkit_version=runtime.__version__, library=LIBRARY_NAME, source=SOURCE_NAME, header=HEADER_NAME,
        host_cflags=" ".join(HOST_CFLAGS), library_flags=" ".join(LIBRARY_FLAGS), m4_cflags=" ".join(M4F_CFLAGS),
        strict_cflags=" ".join(STRICT_CFLAGS),
    )
    return GeneratedPolicy(
        files={HEADER_NAME: header, SOURCE_NAME: source, MAKEFILE_NAME: makefile},
        weights_format=fmt,
        weights_sha256=digest,
        weights_bytes=int(sum(array.nbytes for _, array in tensors)),
        identity=identity,
    )
