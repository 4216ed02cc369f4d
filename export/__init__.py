"""Export of a trained model into the encoder / mask / fusion ONNX graphs."""
