"""The command-line tools around the policy: `convert` (the authors' checkpoints), `export_onnx`
(simvla-export), `offline_vlm` (offline VLM directories), `policy_server`, `presets` (simvla-preset)."""
