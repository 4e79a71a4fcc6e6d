"""policy.onnx: the exported policy as one ONNX graph, obs (b, n_obs) -> action (b, 4).

Built with the `onnx` package's helper API from policy.bin's tensors: the observation
normaliser and its clip, the actor's layers, the tanh and the action scale, the mirror
average where the manifest has one (the second pass shares the first's weights), and
the env's clip of the increment to +-pi/10 (a no-op for a tanh times a scale <= pi/10).
Opset OPSET; the batch dimension is symbolic ("b").
"""

import numpy as np
import onnx
from onnx import helper, numpy_helper

from lehpa_mjx.sim import constants

ONNX_NAME = "policy.onnx"
OPSET = 17
INPUT, OUTPUT = "obs", "action"
_ACTIVATION_OPS = {"relu": "Relu", "tanh": "Tanh", "linear": "Identity"}


def _scalar(name: str, value: float):
    return numpy_helper.from_array(np.asarray(value, np.float32), name)


def build_model(tensors, manifest) -> onnx.ModelProto:
    """The ONNX model of a policy: `tensors` {name: float32 array} as policy_numpy.load_tensors
    gives them, `manifest` its validated policy.json."""
    norm = manifest["normalizer"]
    initializers = [
        numpy_helper.from_array(np.asarray(tensors[norm["mean"]], np.float32), "obs_mean"),
        numpy_helper.from_array(np.asarray(tensors[norm["std"]], np.float32), "obs_std"),
        _scalar("obs_clip_low", -float(tensors[norm["clip"]].reshape(()))),
        _scalar("obs_clip_high", float(tensors[norm["clip"]].reshape(()))),
        _scalar("action_scale", float(np.float32(manifest["action_scale"]))),
        _scalar("action_low", -float(np.float32(constants.ACTION_SCALE_RAD))),
        _scalar("action_high", float(np.float32(constants.ACTION_SCALE_RAD))),
    ]
    for layer in manifest["layers"]:
        for key in ("kernel", "bias"):
            initializers.append(numpy_helper.from_array(np.asarray(tensors[layer[key]], np.float32), layer[key]))
    nodes = []

    def forward(x: str, tag: str) -> str:
        """The normaliser and the layers on tensor `x`: the name of the scaled action."""
        name = lambda op: f"{tag}{op}"
        nodes.append(helper.make_node("Sub", [x, "obs_mean"], [name("centred")]))
        nodes.append(helper.make_node("Div", [name("centred"), "obs_std"], [name("scaled")]))
        nodes.append(helper.make_node("Clip", [name("scaled"), "obs_clip_low", "obs_clip_high"], [name("x0")]))
        x = name("x0")
        for i, layer in enumerate(manifest["layers"]):
            nodes.append(helper.make_node("MatMul", [x, layer["kernel"]], [name(f"{layer['name']}_matmul")]))
            nodes.append(helper.make_node("Add", [name(f"{layer['name']}_matmul"), layer["bias"]], [name(f"pre{i}")]))
            nodes.append(helper.make_node(_ACTIVATION_OPS[layer["activation"]], [name(f"pre{i}")], [name(f"x{i + 1}")]))
            x = name(f"x{i + 1}")
        nodes.append(helper.make_node("Mul", [x, "action_scale"], [name("scaled_action")]))
        return name("scaled_action")

    action = forward(INPUT, "")
    mirror = manifest.get("mirror")
    if mirror is not None:
        initializers += [
            numpy_helper.from_array(np.asarray(mirror["observation_index"], np.int64), "mirror_obs_index"),
            numpy_helper.from_array(np.asarray(mirror["action_index"], np.int64), "mirror_action_index"),
            _scalar("half", 0.5),
        ]
        nodes.append(helper.make_node("Gather", [INPUT, "mirror_obs_index"], ["mirrored_obs"], axis=1))
        mirrored = forward("mirrored_obs", "mirrored_")
        nodes.append(helper.make_node("Gather", [mirrored, "mirror_action_index"], ["mirrored_back"], axis=1))
        nodes.append(helper.make_node("Add", [action, "mirrored_back"], ["action_sum"]))
        nodes.append(helper.make_node("Mul", ["action_sum", "half"], ["action_mean"]))
        action = "action_mean"
    nodes.append(helper.make_node("Clip", [action, "action_low", "action_high"], [OUTPUT]))
    graph = helper.make_graph(
        nodes,
        "lehpa_mjx_policy",
        [helper.make_tensor_value_info(INPUT, onnx.TensorProto.FLOAT, ["b", manifest["observation_size"]])],
        [helper.make_tensor_value_info(OUTPUT, onnx.TensorProto.FLOAT, ["b", manifest["action_size"]])],
        initializers,
    )
    model = helper.make_model(
        graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="lehpa_mjx.export", producer_version="1"
    )
    model.doc_string = (
        f"obs (b, {manifest['observation_size']}) raw SI units in the order of contract.json -> "
        f"action (b, {manifest['action_size']}) joint-target increments, rad ({', '.join(manifest['action_joints'])})"
    )
    onnx.checker.check_model(model, full_check=True)
    return model


def serialize(tensors, manifest) -> bytes:
    """policy.onnx's bytes."""
    return build_model(tensors, manifest).SerializeToString()
