"""Paper-scale experiments: they sit on top of the library and own all files, bars and plots."""
