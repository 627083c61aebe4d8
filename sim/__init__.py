"""The simulated glove: everything a real camera does not need.

- `sim.motion`: the glove's library motion (postures, turns, sway), a function of seed and time.
- `sim.render`: the renderer (glove, rings, palm markers, background, sensor) with ground truth.
- `sim.source`: the sim camera source of `camera-agent --source sim`.
- `sim.sequence`: rendered evaluation sequences and blob ground truth.
- `sim.training`: ring-classifier training data from renders.
"""
