"""adadex_drake: AdaDexGrasp visuo-tactile dexterous grasping on Drake."""
__version__ = "0.1.0"
