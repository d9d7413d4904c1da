"""Training the class-agnostic Mask R-CNN on COCO-format instance datasets."""
