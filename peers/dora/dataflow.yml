# The dora-rs peer of `agriloc bench latency`'s chain baseline (written by --peers,
# which fills in the binary, the cycle count and the result directory).
# source: 128 B (FlowSample) at 250 Hz -> relay: 480 B (FusedPose) per input -> sink
nodes:
  - id: source
    path: target/release/agriloc-dora-peer
    args: source --bytes 128 --cycles 15000 --out out
    outputs:
      - flow
  - id: relay
    path: target/release/agriloc-dora-peer
    args: relay --bytes 480 --out out
    inputs:
      flow: source/flow
    outputs:
      - pose
  - id: sink
    path: target/release/agriloc-dora-peer
    args: sink --cycles 15000 --out out
    inputs:
      pose: relay/pose
