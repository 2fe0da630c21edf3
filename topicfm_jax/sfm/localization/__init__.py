"""Visual localization against a model: queries and poses files (`queries`), retrieval of the model images
to match (`retrieval`), 2D-3D matches and absolute pose (`absolute_pose`), the kept record of finished
queries and hloc's files (`query_record`), and the whole step (`localize.run_localization`)."""
