"""The SPHEAR Blender extension (UI -> bridge -> sphear_core); see blender_manifest.toml.

Only ``bridge/`` moves arrays into and out of bpy. The panels and operators arrive with the
extension issue; until then this package holds the bridge, which the generators share.
"""
