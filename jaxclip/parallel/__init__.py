"""Scale-out: the device mesh and the multi-process runtime."""
