"""Running a learner against a simulator (or a dataset) into a run folder: the training
loop, the learners, checkpoints, the simulator worker and the run-folder writer."""
