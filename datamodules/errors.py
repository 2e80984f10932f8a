"""The error of every dataroot check: a file, table, field or image not in the nuScenes format."""


class DatasetFormatError(ValueError):
    """A dataroot, table, map or image is missing or not in the nuScenes format."""
