"""Instance segmentation plug-ins, appearance embeddings and temporal association of object ids."""
