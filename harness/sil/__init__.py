"""Software in the loop: an external controller process against the MuJoCo truss.

protocol   the wire messages (protobuf, one definition for the wire and the MCAP) and framing
server     listener, handshake, the per-tick exchange as the loop's external controller, pacing, timing
export     the exported controller document (JSON)
run        ``harness export-controller`` and ``harness sil`` on an identified run
"""
