"""mvreg's files, written and read in one place: atomic writes (:mod:`.atomic`), training checkpoints
(:mod:`.checkpoints`), a checkpoint's record of its CT and landmarks files (:mod:`.datafiles`) and the detector /
pose JSON files the commands exchange (:mod:`.geometry`)."""
