"""mvreg's files, written and read in one place: atomic writes (:mod:`.atomic`), training checkpoints
(:mod:`.checkpoints`) and the detector / pose JSON files the commands exchange (:mod:`.files`)."""
