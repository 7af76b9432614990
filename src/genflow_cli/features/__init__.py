"""What both stages compute from images: the Lite0 image encoder and the edge/depth alignment of a render."""
