"""What a viewer sees of a performer: the record's joint tree as Foxglove transforms and a
skeleton drawing (docs/FOXGLOVE.md). The encoders are pure (numpy in, protobuf bytes out); only
the live server and the schemas touch Foxglove's SDK, imported when used."""
