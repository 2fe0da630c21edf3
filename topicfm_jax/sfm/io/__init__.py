"""What the SfM steps read and write besides the raw matches: the image folder (`images`), hloc's
features.h5 / matches.h5 (`hloc_files`), binary COLMAP models read in parts (`model_files`) and the top
view of a model (`topview`)."""
