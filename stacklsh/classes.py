"""Class tables shared by the core, the trainer and the fleet."""

#: The five Oakland 3-D classes, in the index order the project uses everywhere.
OAKLAND_CLASSES = ("vegetation", "wire", "pole", "ground", "facade")

#: Label value meaning "geometry only": the point shapes features and context but is never trained on.
UNLABELLED = 255
