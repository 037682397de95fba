"""VISTA's browser inspector (viser). Reads what the pipeline writes; holds none of its math."""
