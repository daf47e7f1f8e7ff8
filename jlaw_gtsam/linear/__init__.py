"""Linearization: learned factors evaluated in batch (``linearizer``), and the block-tridiagonal solve of chain
graphs (``chain``)."""
