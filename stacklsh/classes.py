"""Class tables shared by the core, the trainer and the fleet.

ASPRS codes
-----------
``stacklsh classify ... --out out.las`` writes each point's class into the LAS
classification field as the ASPRS code of :data:`ASPRS_CODE_OF_CLASS` (LAS 1.4 R15,
table "ASPRS Standard Point Classes" of point formats 6-10):

=====  ==========  ==========  ==============================================
index  class       ASPRS code  ASPRS meaning
=====  ==========  ==========  ==============================================
0      vegetation  5           high vegetation
1      wire        14          wire - conductor (phase)
2      pole        64          user definable (see below)
3      ground      2           ground
4      facade      6           building
=====  ==========  ==========  ==============================================

ASPRS has no class for a street pole (lamp post, sign post, utility pole). Code 15,
"transmission tower", is a lattice tower of a power line, and a tool that reads 15
would treat our poles as such; codes 19-63 are reserved for ASPRS. So poles get 64,
the first user-definable code (64-255). Point formats 0-5 keep the class in 5 bits
(0-31) and cannot hold 64: writing a pole into such a file raises (see
:func:`stacklsh.io.write_las`).
"""

#: The five Oakland 3-D classes, in the index order the project uses everywhere.
OAKLAND_CLASSES = ("vegetation", "wire", "pole", "ground", "facade")

#: ASPRS LAS classification code of each class, indexed like :data:`OAKLAND_CLASSES`:
#: vegetation 5 (high vegetation), wire 14 (wire - conductor), pole 64 (user definable:
#: ASPRS has no pole class), ground 2, facade 6 (building).
ASPRS_CODE_OF_CLASS = (5, 14, 64, 2, 6)

#: Label value meaning "geometry only": the point shapes features and context but is never trained on.
UNLABELLED = 255
