"""The research engines beside the teaching files: baselines, presets and ablations."""
