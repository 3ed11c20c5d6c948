"""File I/O: model files (npz + JSON header, no pickle), meshes and images."""
