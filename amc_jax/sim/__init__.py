"""Built-in MuJoCo dual-arm world: scenes, scripted experts, recording, closed-loop environment."""
