"""Export a PrismAD model to one self-describing ONNX file (docs/ARCHITECTURE.md §4).

The graph holds the whole model: uint8 normalisation, backbone, perception, partition, router
(top-K by comparisons), the three experts, fusion and decoding. The batch dimension ``B`` is
dynamic; the temporal state enters as ``state_*`` inputs and leaves as ``next_state_*`` outputs
(names from :mod:`prismad.interface`); ``top_k`` and ``expert_mask`` are per-sample inputs.

Execution modes:

- ``sparse`` (default): each expert runs on the rows that activate it only. The interaction
  expert is active on every row (docs/ARCHITECTURE.md §1), so it runs in the main graph on all rows, and its
  weighted outputs start the fused ones. With the dynamo exporter geometry and intent each sit
  in an ``If`` (``torch.cond`` in the model) on "some row activates it": the then-branch gathers
  the expert's rows (``NonZero -> Gather``), runs the expert and adds its weighted outputs into
  the fused ones (``index_add``); the else-branch passes the fused outputs through (4
  ``Identity``). A skipped expert is one ``If`` node and its else-branch instead of its whole
  sub-graph dispatched on 0-row tensors. The ``If`` nodes are named
  ``expert_<name>_if`` and the nodes of their branches ``expert_<name>/then/...`` and
  ``.../else/...``, with metadata ``prismad.expert`` (profiles map nodes to experts by it). The
  legacy exporter cannot trace ``torch.cond``: its sparse graph runs skipped experts on 0-row
  tensors (every op is checked to accept 0 rows under ONNX Runtime, all optimisations on).
- ``dense``: every expert on every row, then weighted by the (exactly 0 for inactive) gates.

Besides the interface outputs the graph has one extra output, ``expert_rows`` (int64 [3]): the
rows each expert's sub-graph actually received in this call (counted from the expert's own
output, inside its ``If`` branch: 0 from the else-branch, so it shows skipping inside the
graph; the interaction expert's is the batch size). It is *not* part of
``prismad.interface.output_specs`` (servers and KServe metadata ignore it); its name is listed
in the metadata key ``prismad.extra_outputs``.

Metadata (``metadata_props``), all strings:

======================== ====================================================================
``prismad.config``        the model config JSON (``ModelConfig.to_json``)
``prismad.interface_version`` / ``prismad.interface``  ``INTERFACE_VERSION`` and
                          ``interface_metadata(cfg)`` JSON
``prismad.input_conventions`` JSON: RGB uint8 0..255 (normalised inside), camera order,
                          command vocabulary, ego-status layout, units
``prismad.execution``     ``sparse`` or ``dense``
``prismad.deformable``    ``fast`` or ``reference`` (the deformable aggregation traced);
                          ``prismad.deformable_form`` its ONNX formulation (``DEFORMABLE_FORMS``)
``prismad.expert_gates``  how many experts sit in their own ``If`` (2, geometry and intent,
                          for a dynamo sparse export; 0 otherwise)
``prismad.weights_sha256`` sha256 of the checkpoint's weights file (the model id uses it)
``prismad.graph_sha256``  sha256 over the file's serialised content except the metadata
                          (graph with every weight, opsets, functions): tamper evidence
``prismad.metadata_sha256`` sha256 over ``graph_sha256`` and every other ``prismad.*`` entry
                          (key and value): the values that decide behaviour (config,
                          execution, weights_sha256, model_id, interface, ...) are covered too
``prismad.model_id``      ``prismad-<config>-<weights_sha256[:12]>`` (as ``TorchPlanner``)
======================== ====================================================================
"""

from __future__ import annotations

import hashlib
import json
import warnings
from collections import OrderedDict
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from prismad.config import (CAMERA_NAMES, COMMANDS, DET_CLASSES, EXPERT_NAMES, MAP_CLASSES, ModelConfig,
                            get_config)
from prismad.interface import (INTERFACE_VERSION, input_names, input_specs, interface_metadata,
                               output_names, output_specs, state_specs)

EXTRA_OUTPUTS = ("expert_rows",)
META_PREFIX = "prismad."
DEFAULT_OPSET = 20


# -- hashing and reading the file (the onnx package parses it) ----------------------------------
def _parse_model(data: bytes | memoryview):
    """The ModelProto of a serialised file (external data not loaded); ``ValueError`` when the
    bytes are not one (a truncated or damaged file)."""
    import onnx
    from google.protobuf.message import DecodeError

    try:
        return onnx.load_model_from_string(data if isinstance(data, bytes) else bytes(data))
    except DecodeError as exc:
        raise ValueError(f"not an ONNX ModelProto: {exc}") from None


def _proto_digest(proto) -> str:
    """sha256 of ``proto`` serialised without its ``metadata_props`` (``proto`` is left as it was)."""
    saved = [(p.key, p.value) for p in proto.metadata_props]
    del proto.metadata_props[:]
    try:
        return hashlib.sha256(proto.SerializeToString()).hexdigest()
    finally:
        for key, value in saved:
            entry = proto.metadata_props.add()
            entry.key, entry.value = key, value


def read_model(data: bytes | memoryview) -> tuple[dict[str, str], str]:
    """(``metadata_props`` as a dict, :func:`graph_digest`) of a serialised ModelProto, parsed
    once; ``ValueError`` on a truncated or damaged file."""
    proto = _parse_model(data)
    return {p.key: p.value for p in proto.metadata_props}, _proto_digest(proto)


def graph_digest(data: bytes | memoryview) -> str:
    """sha256 of a serialised ModelProto without its ``metadata_props``.

    Covers the graph (every node and initializer), opsets, functions and IR version; the
    metadata (which stores this digest) is left out. Raises ``ValueError`` on a truncated file.
    """
    return read_model(data)[1]


_DIGEST_KEYS = ("graph_sha256", "metadata_sha256")


def metadata_digest(meta: dict[str, str], graph_sha256: str) -> str:
    """sha256 over the graph digest and every ``prismad.*`` metadata entry but the digests.

    ``meta``: the file's metadata (keys with the ``prismad.`` prefix; other keys are ignored),
    values as stored. Bound to the graph, so metadata moved from another export is refused.
    """
    entries = {k[len(META_PREFIX):]: v for k, v in meta.items() if k.startswith(META_PREFIX)}
    for name in _DIGEST_KEYS:
        entries.pop(name, None)
    h = hashlib.sha256(f"prismad-metadata-v1|{graph_sha256}".encode())
    for name in sorted(entries):
        h.update(json.dumps([name, entries[name]], ensure_ascii=True).encode() + b"\n")
    return h.hexdigest()


def seal(proto, meta: dict[str, str]) -> tuple[bytes, str]:
    """Set ``proto``'s metadata to ``meta`` (keys without prefix) plus both digests; return
    (the serialised file, its graph digest)."""
    del proto.metadata_props[:]
    for k, v in meta.items():
        entry = proto.metadata_props.add()
        entry.key, entry.value = META_PREFIX + k, v
    digest = _proto_digest(proto)
    for key, value in (("graph_sha256", digest),
                       ("metadata_sha256", metadata_digest(
                           {META_PREFIX + k: v for k, v in meta.items()}, digest))):
        entry = proto.metadata_props.add()
        entry.key, entry.value = META_PREFIX + key, value
    data = proto.SerializeToString()
    if graph_digest(data) != digest:  # the metadata sits outside the hashed fields
        raise RuntimeError("graph digest changed when the metadata was added")
    return data, digest


def verify_model_bytes(data: bytes, where: str = "model", config: ModelConfig | str | None = None,
                       execution: str | None = None, weights_sha256: str | None = None):
    """Check an exported file's bytes; return (metadata without prefix, config, graph digest).

    Raises ``ValueError`` with a one-line reason: not a PrismAD export, truncated or edited
    (graph digest), another interface version, another config / execution / weights.
    """
    try:
        raw, digest = read_model(data)
    except ValueError as exc:
        raise ValueError(f"{where}: not a readable ONNX file ({exc}; truncated?)") from None
    meta = {k[len(META_PREFIX):]: v for k, v in raw.items() if k.startswith(META_PREFIX)}
    for key in ("config", "interface_version", "graph_sha256", "execution", "weights_sha256"):
        if key not in meta:
            raise ValueError(f"{where}: not a PrismAD export (metadata {META_PREFIX}{key} missing)")
    if meta["graph_sha256"] != digest:
        raise ValueError(f"{where}: the graph or its weights do not match the hash stored at export "
                         "(file truncated or edited); re-export it")
    if meta["interface_version"] != INTERFACE_VERSION:
        raise ValueError(f"{where}: exported for interface version {meta['interface_version']}, "
                         f"this code speaks {INTERFACE_VERSION}; re-export it")
    if "metadata_sha256" not in meta:
        raise ValueError(f"{where}: exported without {META_PREFIX}metadata_sha256 (an older "
                         "export, or its metadata was edited); re-export it")
    if meta["metadata_sha256"] != metadata_digest(raw, digest):
        raise ValueError(f"{where}: its metadata does not match the hash stored at export "
                         "(metadata edited); re-export it")
    try:
        cfg = ModelConfig.from_json(meta["config"])
    except (ValueError, TypeError, KeyError) as exc:
        raise ValueError(f"{where}: its config metadata is invalid ({exc})") from None
    if config is not None:
        want = get_config(config) if isinstance(config, (str, Path)) else config
        if want.to_dict() != cfg.to_dict():
            a, b = _flat(want.to_dict()), _flat(cfg.to_dict())
            diff = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
            raise ValueError(f"{where}: exported from config {cfg.name!r}, expected {want.name!r} "
                             f"(differs in {', '.join(diff[:6])})")
    if execution is not None and execution != meta["execution"]:
        raise ValueError(f"{where}: exported with {meta['execution']} execution, expected {execution}")
    if weights_sha256 is not None and weights_sha256 != meta["weights_sha256"]:
        raise ValueError(f"{where}: exported from weights {meta['weights_sha256'][:12]}, "
                         f"expected {weights_sha256[:12]}")
    return meta, cfg, digest


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def read_metadata(data: bytes | memoryview) -> dict[str, str]:
    """``metadata_props`` of a serialised ModelProto."""
    return read_model(data)[0]


def state_dict_sha256(model) -> str:
    """sha256 of a model's state dict (names, dtypes, shapes, bytes) when no file exists."""
    h = hashlib.sha256()
    for k, v in sorted(model.state_dict().items()):
        t = v.detach().cpu().contiguous()
        h.update(f"{k}|{t.dtype}|{list(t.shape)}\n".encode())
        h.update(t.reshape(-1).view(__import__("torch").uint8).numpy().tobytes())
    return h.hexdigest()


def input_conventions(cfg: ModelConfig) -> dict:
    return {
        "images": f"RGB uint8 0..255 [B, {cfg.num_cameras}, {cfg.image_height}, {cfg.image_width}, 3], "
                  "scaled to the input width and cropped from the top (prismad.preprocess); "
                  "normalised (ImageNet mean/std) inside the graph",
        "camera_order": list(CAMERA_NAMES),
        "commands": {str(i): c for i, c in enumerate(COMMANDS)},
        "ego_status": ["accel_x", "accel_y", "accel_z", "rot_rate_x", "rot_rate_y", "rot_rate_z",
                       "vel_x", "vel_y", "vel_z", "steering"],
        "ego_status_used": bool(cfg.use_ego_status),
        "experts": list(EXPERT_NAMES),
        "detection_classes": list(DET_CLASSES),
        "map_classes": list(MAP_CLASSES),
        "frame": "ego: rear-axle centre, x forward, y left, z up; metres, radians, seconds",
        "dt": "float32 seconds since the sequence's previous frame (0 on a first frame)",
        "state": "feed next_state_* back as state_*; state_valid False ignores the state",
        "top_k": "int64 1..3 per row; expert_mask keeps interaction; checked by "
                 "prismad.interface.validate_batch (the graph cannot raise)",
    }


# -- the exported module -------------------------------------------------------------------------
def _export_module(model, execution: str, trace: str):
    import torch

    cfg = model.cfg
    in_names = [s.name for s in input_specs(cfg)]
    st_names = [s.name for s in state_specs(cfg)]
    out_names = [s.name for s in output_specs(cfg)]

    class PrismADGraph(torch.nn.Module):
        """Flat tensors in (interface order), flat tensors out (+ ``expert_rows``)."""

        def __init__(self):
            super().__init__()
            self.model = model

        def forward(self, *args):
            inputs = dict(zip(in_names, args[: len(in_names)]))
            state = dict(zip(st_names, args[len(in_names):]))
            out, new_state, aux = self.model(inputs, state, execution=execution, trace=trace)
            # rows each expert produced = rows it received, counted inside the graph (inside
            # the expert's If in sparse mode), so ONNX reports what each sub-graph processed
            rows = torch.stack(aux["expert_rows"])
            return tuple(out[k] for k in out_names) + tuple(new_state[k] for k in st_names) + (rows,)

    return PrismADGraph()


def example_args(cfg: ModelConfig, batch: int = 3, valid: bool = True):
    """Example inputs that exercise every routing case (K = 1, 2, 3; a mask): random images,
    the default camera rig, a zero state marked ``valid``."""
    import torch

    g = torch.Generator().manual_seed(0)
    specs = input_specs(cfg)
    ex = {}
    for s in specs:
        shape = s.concrete_shape(batch)
        if s.dtype == "uint8":
            ex[s.name] = torch.randint(0, 256, shape, dtype=torch.uint8, generator=g)
        elif s.dtype == "float32":
            ex[s.name] = torch.randn(shape, generator=g) * 0.1
    from prismad.camera import default_rig, native_hw
    from prismad.preprocess import ego2img_from_calib

    ks, cam2ego = default_rig()
    rig = ego2img_from_calib(ks, cam2ego, native_hw(), (cfg.image_height, cfg.image_width))
    ex["ego2img"] = torch.from_numpy(rig[: cfg.num_cameras]).expand(batch, -1, -1, -1).clone()
    ex["ego2world"] = torch.eye(4).expand(batch, 4, 4).clone()
    ex["dt"] = torch.full((batch,), 0.5)
    ex["command"] = torch.arange(batch) % 3
    ex["top_k"] = torch.arange(batch) % 3 + 1
    ex["expert_mask"] = torch.ones(batch, 3, dtype=torch.bool)
    ex["expert_mask"][0, 2] = False
    st = {}
    for s in state_specs(cfg):
        shape = s.concrete_shape(batch)
        st[s.name] = (torch.full(shape, valid) if s.dtype == "bool" else torch.zeros(shape))
    st["ego2world"] = torch.eye(4).expand(batch, 4, 4).clone()
    return tuple(ex[s.name] for s in specs) + tuple(st[s.name] for s in state_specs(cfg))


@contextmanager
def _eval_mode(model):
    """The model in eval mode for the duration of an export (its training mode restored)."""
    training = model.training
    model.eval()
    try:
        yield
    finally:
        model.train(training)


def trace_onnx(make_module, model, args: tuple, input_names, output_names, opset: int,
               exporter: str = "auto", optimize: bool = True, check=None):
    """Trace a module over ``model`` to ONNX: the dynamo exporter (``torch.cond`` experts: each
    gated expert in an ``If``), falling back to the legacy TorchScript one under ``auto``.

    ``make_module(kind)``: a fresh ``torch.nn.Module`` taking the flat tensors ``args``
    (batch first); the batch is dynamic in every input and every output but the last
    (``expert_rows``). ``check(proto, kind)`` may raise to reject a graph, and the next
    exporter is tried. Returns ``(ModelProto, exporter, errors of the attempts that failed)``;
    raises ``RuntimeError`` naming every failure when none succeeds. The export API of this
    package for graphs other than the whole model (``benchmarks/head.py``).
    """
    import inspect
    import io

    import onnx
    import torch

    names_in, names_out = list(input_names), list(output_names)
    errors = []
    order = {"auto": ("dynamo", "legacy"), "dynamo": ("dynamo",), "legacy": ("legacy",)}[exporter]
    for kind in order:
        module = make_module(kind)
        try:
            with _eval_mode(model), torch.no_grad(), \
                    warnings.catch_warnings():
                warnings.simplefilter("ignore")
                if kind == "dynamo":
                    batch = torch.export.Dim("B", min=1, max=1 << 16)
                    shapes = tuple({0: batch} for _ in args)
                    varargs = any(p.kind is p.VAR_POSITIONAL
                                  for p in inspect.signature(module.forward).parameters.values())
                    program = torch.onnx.export(
                        module, args, dynamo=True, dynamic_shapes=(shapes,) if varargs else shapes,
                        input_names=names_in, output_names=names_out, opset_version=opset,
                        optimize=optimize, verbose=False)
                    proto = program.model_proto
                else:
                    buf = io.BytesIO()
                    axes = {n: {0: "B"} for n in names_in + names_out[:-1]}
                    torch.onnx.export(module, args, buf, dynamo=False, input_names=names_in,
                                      output_names=names_out, dynamic_axes=axes, opset_version=opset,
                                      do_constant_folding=True)
                    proto = onnx.load_from_string(buf.getvalue())
            if check is not None:
                check(proto, kind)
            return proto, kind, errors
        except Exception as exc:  # noqa: BLE001 - try the next exporter, report all failures
            errors.append(f"{kind}: {type(exc).__name__}: {str(exc).splitlines()[0][:300]}")
    raise RuntimeError("ONNX export failed: " + " | ".join(errors))


# The last traced graphs (serialised) and what they were traced from: the same model exported
# at several precisions (``prismad bench precision``, the precision tests), in both execution
# modes, is traced once per mode. Kept while they take at most _KEEP_TRACE_BYTES together (the
# newest is always kept): a few small models' traces, one of the paper model (~0.5 GB).
_TRACES: "OrderedDict[tuple, tuple]" = OrderedDict()
_KEEP_TRACE_BYTES = 256 * 2**20


def _traced(model, content: str, execution: str, opset: int, exporter: str, optimize: bool,
            deformable: str):
    """(a fresh ModelProto, exporter, errors) of ``model`` (``content``: its
    :func:`state_dict_sha256`) traced with the ``deformable`` aggregation; a repeat of a recent
    trace (the same weights by content, config, fusion and options; ``_TRACES``) is loaded from
    its bytes instead of traced again. Traces of the legacy exporter (seconds) are not kept."""
    import onnx

    from prismad.model.perception import DeformableAggregation, set_deformable_impl

    key = (content, model.cfg.to_json(), getattr(model, "fusion", ""), execution,
           opset, exporter, optimize, deformable)
    if key not in _TRACES:
        modules = [m for m in model.modules() if isinstance(m, DeformableAggregation)]
        impls = [m.impl for m in modules]
        set_deformable_impl(model, deformable)
        try:
            proto, kind, errors = _to_onnx_proto(model, execution, opset, exporter, optimize)
        finally:
            for m, impl in zip(modules, impls):
                m.impl = impl
        if exporter == "legacy":  # quick to trace again: it does not push out a dynamo trace
            return proto, kind, list(errors)
        _TRACES[key] = (proto.SerializeToString(), kind, errors)
        while len(_TRACES) > 1 and sum(len(t[0]) for t in _TRACES.values()) > _KEEP_TRACE_BYTES:
            _TRACES.popitem(last=False)
    _TRACES.move_to_end(key)
    data, kind, errors = _TRACES[key]
    return onnx.load_model_from_string(data), kind, list(errors)


def _to_onnx_proto(model, execution: str, opset: int, exporter: str, optimize: bool):
    """The whole model traced (:func:`trace_onnx`); return (ModelProto, exporter, errors)."""
    cfg = model.cfg

    def module(kind):
        if kind == "legacy":
            # TorchScript traces the fast aggregation's data-dependent sample count as a
            # constant: the legacy graph takes the reference aggregation (same values)
            from prismad.model.perception import DeformableAggregation

            for m in model.modules():
                if isinstance(m, DeformableAggregation):
                    m.impl = "reference"
        return _export_module(model, execution, kind)

    return trace_onnx(module, model, example_args(cfg), input_names(cfg),
                      output_names(cfg) + list(EXTRA_OUTPUTS), opset, exporter, optimize)


def export_onnx(model, out: str | Path, execution: str = "sparse", opset: int = DEFAULT_OPSET,
                weights_sha256: str | None = None, exporter: str = "auto", optimize: bool = True,
                precision: str = "fp32", deformable: str = "fast", calibration_frames: int = 8) -> dict:
    """Export ``model`` (a stage-3 :class:`PrismAD`) to ``out``; return a summary dict.

    ``weights_sha256``: hash of the checkpoint's weights file (``prismad.checkpoint.weights_hash``);
    from an in-memory model it defaults to a hash of the state dict. ``exporter``: ``auto``
    (dynamo, falling back to the legacy TorchScript exporter), ``dynamo`` or ``legacy``.
    ``precision``: ``fp32``; ``fp16`` (every float tensor in half precision except the graph's
    inputs and outputs, ops ONNX Runtime has no half kernel for on the CPU kept in fp32); or
    ``int8`` (ONNX Runtime static quantisation, QDQ format, of the backbone's and neck's
    convolutions: int8 per-channel weights, uint8 activations calibrated (min/max) on
    ``calibration_frames`` synthetic val frames). The experts' ``If`` gates and ``expert_rows``
    are the same in every variant. ``deformable``: the deformable aggregation traced (``fast``,
    or ``reference`` for comparisons).
    """
    if execution not in ("sparse", "dense"):
        raise ValueError("execution must be 'sparse' or 'dense'")
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}")
    if deformable not in ("fast", "reference"):
        raise ValueError("deformable must be 'fast' or 'reference'")
    if exporter not in ("auto", "dynamo", "legacy"):
        raise ValueError("exporter must be 'auto', 'dynamo' or 'legacy'")
    if getattr(model, "stage", 3) != 3:
        raise ValueError("export needs the stage-3 model (router on)")
    if not 17 <= int(opset) <= 23:
        raise ValueError("opset must be between 17 and 23")
    cfg = model.cfg
    content = state_dict_sha256(model)  # the trace cache's key, and the weights' id without a file
    proto, kind, fallback_errors = _traced(model, content, execution, int(opset), exporter, optimize,
                                           deformable)
    weights_sha256 = weights_sha256 or content
    _check_names(proto, cfg)
    _strip_trace_metadata(proto.graph)
    gates = label_expert_gates(proto.graph)
    if kind == "dynamo" and execution == "sparse" and sorted(gates) != list(GATED_EXPERTS):
        raise RuntimeError(f"the sparse export has If nodes for experts {sorted(gates)}, "
                           f"expected {list(GATED_EXPERTS)}")
    proto, quant = _to_precision(proto, cfg, precision, calibration_frames)

    import torch

    meta = {
        "config": cfg.to_json(),
        "config_name": cfg.name,
        "interface_version": INTERFACE_VERSION,
        "interface": json.dumps(interface_metadata(cfg)),
        "input_conventions": json.dumps(input_conventions(cfg)),
        "execution": execution,
        "extra_outputs": json.dumps(list(EXTRA_OUTPUTS)),
        "weights_sha256": weights_sha256,
        "model_id": f"prismad-{cfg.name}-{weights_sha256[:12]}" + ("-checked" if cfg.planner.collision_check else ""),
        "exporter": kind,
        "expert_gates": str(len(gates)),
        "torch_version": torch.__version__,
        "precision": precision,
        "deformable": deformable,
        "deformable_form": DEFORMABLE_FORMS[deformable],
    }
    data, digest = _write(proto, meta, cfg, execution, out)
    return _summary(out, data, digest, proto, meta, cfg, quant, fallback_errors, int(opset))


def _to_precision(proto, cfg: ModelConfig, precision: str, calibration_frames: int):
    """``proto`` (fp32, its experts' If gates labelled) at ``precision``: (proto, summary)."""
    gates = sorted(n.name for n in proto.graph.node if n.op_type == "If")
    quant = {}
    if precision == "fp16":
        proto, quant = to_fp16(proto, cfg)
    elif precision == "int8":
        proto, quant = quantize_int8(proto, cfg, frames=calibration_frames)
    if precision != "fp32":  # the gates must survive the conversion, names and all
        names = sorted(n.name for n in proto.graph.node if n.op_type == "If")
        if names != gates:
            raise RuntimeError(f"the {precision} graph lost the experts' If gates ({names})")
    return proto, quant


def _write(proto, meta: dict, cfg: ModelConfig, execution: str, out) -> tuple[bytes, str]:
    """Seal ``proto`` with ``meta``, check it (ONNX checker, a zero-row run under ONNX Runtime)
    and write it to ``out`` atomically; (the file's bytes, graph digest)."""
    import onnx

    proto.producer_name = "prismad"
    proto.doc_string = f"PrismAD ({cfg.name}, {execution} experts); see metadata_props prismad.*"
    data, digest = seal(proto, meta)
    onnx.checker.check_model(proto, full_check=True)
    zero_row_check(data, cfg, execution)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_bytes(data)
    tmp.replace(out)  # atomic: a reader never sees half a model
    return data, digest


def _summary(out, data: bytes, digest: str, proto, meta: dict, cfg: ModelConfig, quant: dict,
             fallback_errors: list, opset, **extra) -> dict:
    """What :func:`export_onnx` and :func:`convert_precision` return about the file written."""
    return {
        "path": str(out),
        "bytes": len(data),
        "exporter": meta.get("exporter"),
        "fallback_errors": list(fallback_errors),
        "execution": meta["execution"],
        "opset": opset,
        "config": cfg.name,
        "model_id": meta.get("model_id"),
        "weights_sha256": meta["weights_sha256"],
        "graph_sha256": digest,
        "interface_version": meta.get("interface_version"),
        "nodes": len(proto.graph.node),
        "expert_if_nodes": int(meta.get("expert_gates", 0)),
        "precision": meta["precision"],
        "deformable": meta.get("deformable"),
        **extra,
        **({"quantization": quant} if quant else {}),
    }


def convert_precision(src: str | Path, out: str | Path, precision: str,
                      calibration_frames: int = 8) -> dict:
    """An fp32 export of this project (``src``, any execution) at ``precision`` without tracing
    the model again (minutes at paper scale): the conversion of :func:`export_onnx` applied to
    its graph, its metadata (config, weights hash, interface, deformable form) carried over.
    The result is the graph a direct ``export_onnx(..., precision=...)`` of the same weights
    writes. Returns the same summary as :func:`export_onnx`."""
    import onnx

    if precision not in ("fp16", "int8"):
        raise ValueError("convert to fp16 or int8 (the source is the fp32 export)")
    src = Path(src)
    if not src.is_file():
        raise FileNotFoundError(2, "no ONNX model", str(src))
    data = src.read_bytes()
    meta, cfg, _ = verify_model_bytes(data, str(src))
    if meta.get("precision", "fp32") != "fp32":
        raise ValueError(f"{src}: is a {meta['precision']} export; convert from the fp32 one")
    proto = onnx.load_model_from_string(data)
    proto, quant = _to_precision(proto, cfg, precision, calibration_frames)
    keep = {k: v for k, v in meta.items() if k not in ("graph_sha256", "metadata_sha256")}
    keep["precision"] = precision
    data, digest = _write(proto, keep, cfg, keep["execution"], out)
    opset = next((o.version for o in proto.opset_import if o.domain in ("", "ai.onnx")), None)
    return _summary(out, data, digest, proto, keep, cfg, quant, [], opset, converted_from=str(src))


# -- precision variants ------------------------------------------------------------------------
PRECISIONS = ("fp32", "fp16", "int8")


# ops kept fp32 in the fp16 variant besides onnxruntime's defaults: ONNX Runtime's CPU provider
# has no half ScatterND/ScatterElements with reduction (the deformable aggregation's index_add);
# the experts' If (about 1 % of the FLOPs) keeps its branches fp32, its inputs cast back
FP16_FP32_OPS = ("ScatterND", "ScatterElements", "If")


def _detach_branches(graph) -> dict:
    """Take the If nodes' branches out of ``graph`` (the converter would half them), each
    node's implicit inputs (outer values its branches read) made explicit extra inputs, so the
    converter casts them back to fp32 like the node's own inputs."""
    saved = {}
    for node in graph.node:
        if node.op_type != "If":
            continue
        implicit = sorted(_subgraph_uses(node))
        attrs = [a for a in node.attribute if a.HasField("g")]
        keep = [_copy_attr(a) for a in node.attribute if not a.HasField("g")]
        branches = [(a.name, _copy_graph(a.g)) for a in attrs]
        saved[node.name] = (len(node.input), implicit, branches)
        del node.attribute[:]
        node.attribute.extend(keep)
        node.input.extend(implicit)
    return saved


def _copy_attr(a):
    c = type(a)()
    c.CopyFrom(a)
    return c


def _copy_graph(g):
    c = type(g)()
    c.CopyFrom(g)
    return c


def _attach_branches(graph, saved: dict) -> None:
    """Undo :func:`_detach_branches` on the converted graph: the branches read the (fp32)
    cast outputs the converter put in front of the extra inputs."""
    from onnx import helper

    for node in graph.node:
        if node.name not in saved:
            continue
        n_own, implicit, branches = saved[node.name]
        rename = {old: new for old, new in zip(implicit, list(node.input)[n_own:]) if old != new}
        del node.input[n_own:]
        for name, g in branches:
            if rename:
                _rename_uses(g, rename)
            node.attribute.append(helper.make_attribute(name, g))


def _rename_uses(graph, rename: dict) -> None:
    own = ({i.name for i in graph.input} | {i.name for i in graph.initializer}
           | {o for n in graph.node for o in n.output})
    here = {k: v for k, v in rename.items() if k not in own}
    if not here:
        return
    for n in graph.node:
        n.input[:] = [here.get(i, i) for i in n.input]
        for a in n.attribute:
            for g in ([a.g] if a.HasField("g") else []) + list(a.graphs):
                _rename_uses(g, here)
    for o in graph.output:
        if o.name in here:  # an output that is an outer value: pass it through a node
            raise RuntimeError(f"branch output {o.name} is an outer value")


def to_fp16(proto, cfg: ModelConfig, max_tries: int = 12):
    """The graph in half precision (``onnxruntime.transformers.float16``; inputs and outputs
    stay fp32). Ops without a half kernel on ONNX Runtime's CPU provider stay fp32:
    :data:`FP16_FP32_OPS` (the experts' If branches whole), and any other the converted graph
    fails on when loaded and run at top-1 and top-3 (its error names the op, then blocked)."""
    import copy
    import re

    import onnxruntime as ort
    from onnxruntime.transformers.float16 import DEFAULT_OP_BLOCK_LIST, convert_float_to_float16

    blocked = list(DEFAULT_OP_BLOCK_LIST) + list(FP16_FP32_OPS)
    so = ort.SessionOptions()
    so.log_severity_level = 4
    inputs, state = numpy_example(cfg, 2)
    feeds = dict(inputs, **{"state_" + k: v for k, v in state.items()})
    for _ in range(max_tries):
        work = copy.deepcopy(proto)
        saved = _detach_branches(work.graph)
        half = convert_float_to_float16(work, keep_io_types=True, op_block_list=blocked,
                                        disable_shape_infer=True)
        _attach_branches(half.graph, saved)
        toposort(half.graph)  # (the converter appends the input casts after their users)
        del half.graph.value_info[:]  # (stale types around the fp32 islands; ORT infers them)
        try:
            sess = ort.InferenceSession(half.SerializeToString(), so, providers=["CPUExecutionProvider"])
            for k in (1, 3):
                feeds["top_k"] = np.full_like(feeds["top_k"], k)
                sess.run(None, feeds)
            return half, {"fp32_ops": sorted(set(blocked) - set(DEFAULT_OP_BLOCK_LIST))}
        except Exception as exc:  # noqa: BLE001 - ORT's own exception types
            text = str(exc)
            m = (re.search(r"implementation for (\w+)\(", text) or re.search(r"with (\w+) opset", text)
                 or re.search(r"running (\w+) node", text))
            if not m or m.group(1) in blocked:
                raise RuntimeError(f"fp16 graph does not run: {text.splitlines()[0][:300]}") from None
            blocked.append(m.group(1))
    raise RuntimeError("fp16 graph does not run (too many ops without half kernels)")


def _subgraph_uses(node) -> set:
    """Outer-scope values a node's sub-graphs read (implicit inputs)."""
    used = set()
    for attr in node.attribute:
        for g in ([attr.g] if attr.HasField("g") else []) + list(attr.graphs):
            own = ({i.name for i in g.input} | {i.name for i in g.initializer}
                   | {o for n in g.node for o in n.output})
            for n in g.node:
                used |= {i for i in n.input if i and i not in own}
                used |= {i for i in _subgraph_uses(n) if i not in own}
            used |= {o.name for o in g.output if o.name not in own}
    return used


def toposort(graph) -> None:
    """Order ``graph``'s nodes (and its sub-graphs') so every node follows the producers of
    its inputs, including the outer values its sub-graphs read; otherwise as they were."""
    import heapq

    nodes = list(graph.node)
    producer = {o: i for i, n in enumerate(nodes) for o in n.output if o}
    deps = []
    for i, n in enumerate(nodes):
        names = {x for x in n.input if x} | _subgraph_uses(n)
        deps.append({producer[x] for x in names if x in producer and producer[x] != i})
        for attr in n.attribute:
            for g in ([attr.g] if attr.HasField("g") else []) + list(attr.graphs):
                toposort(g)
    users = [[] for _ in nodes]
    for i, d in enumerate(deps):
        for j in d:
            users[j].append(i)
    left = [len(d) for d in deps]
    ready = [i for i, c in enumerate(left) if c == 0]
    heapq.heapify(ready)
    order = []
    while ready:
        i = heapq.heappop(ready)
        order.append(i)
        for u in users[i]:
            left[u] -= 1
            if left[u] == 0:
                heapq.heappush(ready, u)
    if len(order) != len(nodes):
        raise RuntimeError("the graph has a cycle")
    del graph.node[:]
    graph.node.extend(nodes[i] for i in order)


def encoder_conv_nodes(graph) -> list[str]:
    """The Conv nodes of the backbone and the neck (module scope ``model.encoder``)."""
    names = []
    for node in graph.node:
        if node.op_type != "Conv":
            continue
        scopes = " ".join(p.value for p in node.metadata_props if p.key in _KEEP_NODE_META)
        if "encoder" in scopes or not scopes:  # (a graph without scopes: every main-graph Conv)
            names.append(node.name)
    return names


def calibration_feeds(cfg: ModelConfig, frames: int = 8):
    """``frames`` synthetic val frames (scene order, the temporal state carried by feeding
    each frame with an empty state marked invalid: the encoder's activations do not depend on
    it) as ONNX Runtime feeds."""
    from prismad.data.dataset import WorldDataset
    from prismad.interface import empty_state

    scenes = max(1, min(4, frames))
    ds = WorldDataset("val", scenes, cfg.image_height, cfg.image_width, keep_scenes=1)
    state = {"state_" + k: v for k, v in empty_state(cfg, 1).items()}
    per_scene = max(1, frames // scenes)
    feeds = []
    for i in range(frames):
        scene, f = i % scenes, (i // scenes) * max(1, ds.frames_per_scene // per_scene)
        item = ds.numpy_item(ds.index(scene, f % ds.frames_per_scene))
        x = {k: np.ascontiguousarray(np.asarray(item[k])[None]) for k in
             ("images", "ego2img", "command", "ego_status", "ego2world", "dt")}
        x["dt"] = x["dt"].astype(np.float32)
        x["command"] = x["command"].astype(np.int64)
        x["top_k"] = np.full(1, 3, np.int64)
        x["expert_mask"] = np.ones((1, 3), np.bool_)
        feeds.append({**x, **state})
    return feeds


def quantize_int8(proto, cfg: ModelConfig, frames: int = 8):
    """ONNX Runtime static quantisation (QDQ) of the encoder's convolutions, calibrated on
    synthetic frames; the rest of the graph (heads, experts, If gates) stays fp32."""
    import tempfile

    import onnx
    from onnxruntime.quantization import (CalibrationDataReader, CalibrationMethod, QuantFormat,
                                          QuantType, quantize_static)

    nodes = encoder_conv_nodes(proto.graph)
    if not nodes:
        raise RuntimeError("no encoder Conv nodes to quantise")

    class Reader(CalibrationDataReader):
        def __init__(self):
            self.it = iter(calibration_feeds(cfg, frames))

        def get_next(self):
            return next(self.it, None)

    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp) / "fp32.onnx", Path(tmp) / "int8.onnx"
        onnx.save(proto, str(src))
        quantize_static(str(src), str(dst), Reader(), quant_format=QuantFormat.QDQ,
                        op_types_to_quantize=["Conv"], nodes_to_quantize=nodes, per_channel=True,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        calibrate_method=CalibrationMethod.MinMax,
                        extra_options={"ActivationSymmetric": False, "WeightSymmetric": True})
        out = onnx.load(str(dst))
    toposort(out.graph)  # (the quantiser's order ignores what the If branches read)
    return out, {"quantized_convs": len(nodes), "calibration_frames": frames, "format": "QDQ",
                 "activations": "uint8 (min/max)", "weights": "int8 per channel"}


_KEEP_NODE_META = ("namespace", "pkg.torch.onnx.name_scopes")


def _strip_trace_metadata(graph) -> None:
    """Keep each node's module scope (profiles map nodes to experts by it); drop the exporter's
    stack traces and FX text (local paths, most of the metadata's bytes)."""
    for node in graph.node:
        keep = [(p.key, p.value) for p in node.metadata_props if p.key in _KEEP_NODE_META]
        del node.metadata_props[:]
        for k, v in keep:
            entry = node.metadata_props.add()
            entry.key, entry.value = k, v
        for attr in node.attribute:
            if attr.HasField("g"):
                _strip_trace_metadata(attr.g)
            for g in attr.graphs:
                _strip_trace_metadata(g)


# how each deformable aggregation is written in ONNX (an export in another form is re-made)
DEFORMABLE_FORMS = {
    # the visible samples, one GridSample per level, their weights from the factorised softmax
    "fast": "gridsample-visible-stacked-factored-rows",
    "reference": "gridsample-all-einsum",  # every point in every camera, then an einsum
}
EXPERT_META = META_PREFIX + "expert"
# the experts a sparse export gates with an If: the interaction expert is active on every row
# (prismad.model.router.top_k_active), so it runs in the main graph on all rows
GATED_EXPERTS = (1, 2)


def _expert_of_branch(graph) -> int | None:
    """The expert whose weights a branch reads most (outer-scope names; the exporter shares
    equal initializers, e.g. the zero biases of a fresh model, so a few may name another)."""
    produced = {o for n in graph.node for o in n.output} | {i.name for i in graph.initializer}
    outer = {name for n in graph.node for name in n.input if name and name not in produced}
    counts = [sum(f"experts.{e}." in name for name in outer) for e in range(len(EXPERT_NAMES))]
    best = max(counts)
    return counts.index(best) if best and counts.count(best) == 1 else None


def label_expert_gates(graph) -> dict[int, object]:
    """Name each expert's ``If`` (``expert_<name>_if``) and every node of its branches
    (``expert_<name>/then/<node>``, ``.../else/<node>``), and mark them all with the metadata
    ``prismad.expert`` = the expert's index. The expert is the one whose weights the
    then-branch reads. Node names become unique across the sub-graphs (the exporter repeats
    some), so ONNX Runtime's profile names each kernel unambiguously. Returns {expert: If node}."""
    gates = {}
    for node in graph.node:
        if node.op_type != "If":
            continue
        branches = {a.name: a.g for a in node.attribute if a.HasField("g")}
        e = _expert_of_branch(branches["then_branch"])
        if e is None or e in gates:
            continue
        gates[e] = node
        prefix = f"expert_{EXPERT_NAMES[e]}"
        node.name = prefix + "_if"
        for attr, sub in branches.items():
            for inner in sub.node:
                inner.name = f"{prefix}/{attr.split('_')[0]}/{inner.name}"
        for n in [node] + [n for sub in branches.values() for n in sub.node]:
            entry = n.metadata_props.add()
            entry.key, entry.value = EXPERT_META, str(e)
    return gates


def expert_of_node(node) -> int | None:
    """Which expert (0, 1, 2) a node of the exported graph belongs to: the ``prismad.expert``
    mark of an expert's ``If`` and its branches, else the module scope (graphs without If)."""
    for p in node.metadata_props:
        if p.key == EXPERT_META:
            return int(p.value)
    for p in node.metadata_props:
        if p.key == "pkg.torch.onnx.name_scopes":
            for e in range(3):
                if f"'model.experts.{e}'" in p.value:
                    return e
    return None


def zero_row_check(data: bytes, cfg: ModelConfig, execution: str) -> None:
    """Run the file under ONNX Runtime (all graph optimisations on) on a top-1 batch, where
    geometry and intent receive 0 rows in sparse mode; every op must accept that."""
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    so.log_severity_level = 4
    sess = ort.InferenceSession(data, so, providers=["CPUExecutionProvider"])
    inputs, state = numpy_example(cfg, 2)
    inputs["top_k"][:] = 1
    feeds = dict(inputs, **{"state_" + k: v for k, v in state.items()})
    try:
        rows = sess.run(["expert_rows"], feeds)[0].tolist()
    except Exception as exc:  # noqa: BLE001
        raise RuntimeError(f"the exported graph fails when an expert gets 0 rows: "
                           f"{str(exc).splitlines()[0][:300]} (try --execution dense)") from None
    want = [2, 0, 0] if execution == "sparse" else [2, 2, 2]
    if rows != want:
        raise RuntimeError(f"expert_rows {rows} on a top-1 batch, expected {want}")


def _check_names(proto, cfg: ModelConfig) -> None:
    got_in = [i.name for i in proto.graph.input]
    got_out = [o.name for o in proto.graph.output]
    want_in, want_out = input_names(cfg), output_names(cfg) + list(EXTRA_OUTPUTS)
    if got_in != want_in or got_out != want_out:
        raise RuntimeError(f"exported names differ from the interface: inputs {got_in}, outputs {got_out}")


def export_checkpoint(checkpoint: str | Path, out: str | Path, **kwargs) -> dict:
    """Load a checkpoint (safetensors + JSON config) and export it; see :func:`export_onnx`."""
    from prismad.checkpoint import load_model, weights_hash, weights_path

    if not weights_path(checkpoint).is_file():
        raise FileNotFoundError(2, "no checkpoint", str(weights_path(checkpoint)))
    model = load_model(checkpoint, collision_check=kwargs.pop("collision_check", None))
    return export_onnx(model, out, weights_sha256=weights_hash(checkpoint), **kwargs)


def numpy_example(cfg: ModelConfig, batch: int, valid: bool = False) -> tuple[dict, dict]:
    """Inputs and state as numpy (for checks after export)."""
    args = example_args(cfg, batch, valid)
    n = len(input_specs(cfg))
    inputs = {s.name: a.numpy() for s, a in zip(input_specs(cfg), args[:n])}
    state = {s.name: a.numpy() for s, a in zip(state_specs(cfg), args[n:])}
    return inputs, {k: np.ascontiguousarray(v) for k, v in state.items()}
