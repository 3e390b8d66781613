"""The deployable controller: a versioned zip bundle (`bundle`) and a runtime that needs only numpy
and onnxruntime (`runtime`)."""
