"""One trial: its phases, the fixed-rate loop, the haptic update law, the stop filter and the safety checks."""
