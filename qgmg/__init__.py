"""qgmg: planning-query-guided model generation for deformable-object manipulation."""

__version__ = "0.1.0"
