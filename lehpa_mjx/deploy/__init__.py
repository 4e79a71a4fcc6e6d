"""What a controller needs besides policy.bin: policy.onnx (onnx_graph), policy.h and
policy_main.c (c_source), and the interface contract, contract.json and CONTRACT.md
(contract). Each is written from policy.bin's tensors and the manifest alone."""
