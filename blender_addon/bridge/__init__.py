"""The only code that moves NumPy arrays into and out of bpy (``foreach_set`` / ``foreach_get``)."""
