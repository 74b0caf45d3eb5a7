"""The data model every room shares: records, poses, answers, result files, errors, safe writes."""
