"""The StackFLOW model: backbone and head, the two stacked conditional flows, and the object the trainer drives."""
