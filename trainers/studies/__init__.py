"""The commands that train many run folders and read them: one module per study."""
