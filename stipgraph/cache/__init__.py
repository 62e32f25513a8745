"""The feature cache, the contract between the stages: schema, writer, reader, check and merge."""
