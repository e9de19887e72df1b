"""The data model, the bottom layer: the 142 tactile channels, the 60 Hz timing and its sections,
a trial and its file, a data set folder and its manifest, the camera's label filter, the
gripper's counts. Imports nothing else from the package."""
