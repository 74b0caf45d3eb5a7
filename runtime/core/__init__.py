"""The data model every room shares: records, poses, conditions, answers, errors, all-or-nothing files."""
