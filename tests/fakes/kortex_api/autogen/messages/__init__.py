"""Message modules of the double (`*_pb2`), as generated from Kinova's .proto files."""
