"""Host-side code for the live rig (serial protocol, host loop, emulator).

Not built yet: this package is where issue 4 (the rig host loop and emulator) lands.  It
holds no code so far, so nothing here can be mistaken for a working rig interface.
"""
