"""The shipped configuration files: grounder.yaml lists exactly node.PARAMETERS (defaults, comments, kinds) and
rcl parses it; grounder.rviz shows the cloud, the box and the label in LIDAR_TOP with the topics' QoS.
(The node started with a params file: test/test_node_config.py.)"""
import re

import pytest
import yaml

rclpy = pytest.importorskip("rclpy", reason="rclpy (ROS 2 Jazzy wheels) is not installed")

from rclpy.exceptions import ParameterUninitializedException  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from lidar_grounding_ros import config_files, messages  # noqa: E402
from lidar_grounding_ros.node import PARAMETERS  # noqa: E402

NODE_KEYS = ("/**", "grounder")
PARAM_INDENT = " " * 4
COMMENTED_KEY = re.compile(r"^    # ([a-z][a-z0-9_]*): (\S.*)$")
FIX = ("Every row of node.PARAMETERS must be in lidar_grounding_ros/config/grounder.yaml under ros__parameters, "
       "with its default and a comment above it starting with (read-only) or (run-time); a parameter without a "
       "default (a Parameter.Type in the table) is commented out as '    # name: example-value'. ")
TYPE_CHECKS = {  # Parameter.Type of a parameter without a default -> is the commented example of that type?
    Parameter.Type.DOUBLE_ARRAY: lambda v: isinstance(v, list) and v and all(type(x) is float for x in v),
    Parameter.Type.INTEGER_ARRAY: lambda v: isinstance(v, list) and v and all(type(x) is int for x in v),
    Parameter.Type.STRING_ARRAY: lambda v: isinstance(v, list) and v and all(type(x) is str for x in v),
    Parameter.Type.DOUBLE: lambda v: type(v) is float, Parameter.Type.INTEGER: lambda v: type(v) is int,
    Parameter.Type.STRING: lambda v: type(v) is str, Parameter.Type.BOOL: lambda v: type(v) is bool,
}


def read_params_file(path=config_files.PARAMS_FILE):
    """{name: (value, commented_out, comment lines above it)} of the file's ros__parameters block."""
    text = path.read_text()
    document = yaml.safe_load(text)
    assert isinstance(document, dict) and len(document) == 1, "one node key (/** or grounder) at the top"
    [node_key] = document
    assert node_key in NODE_KEYS, f"the file is keyed by {node_key!r}, not one of {NODE_KEYS}"
    assert list(document[node_key]) == ["ros__parameters"], document[node_key].keys()
    active = document[node_key]["ros__parameters"]
    entries, comments, inside = {}, [], False
    for line in text.splitlines():
        if line.strip() == "ros__parameters:":
            inside = True
            continue
        if not inside or not line.strip():
            continue
        assert line.startswith(PARAM_INDENT), f"a line outside the parameter block after it: {line!r}"
        commented = COMMENTED_KEY.match(line)
        if commented:
            name, value = commented.group(1), yaml.safe_load(commented.group(2))
            assert name not in entries, f"{name} is in the file twice"
            entries[name] = (value, True, comments)
            comments = []
        elif line.lstrip().startswith("#"):
            comments.append(line.strip()[1:].strip())
        else:
            name = line.strip().split(":", 1)[0]
            assert name not in entries, f"{name} is in the file twice"
            entries[name] = (active[name], False, comments)
            comments = []
    assert set(active) == {n for n, (_, commented, _) in entries.items() if not commented}
    return entries


def test_params_file_lists_exactly_the_parameter_table():
    entries = read_params_file()
    missing = [name for name in PARAMETERS if name not in entries]
    assert not missing, FIX + f"grounder.yaml lacks {missing}."
    unknown = [name for name in entries if name not in PARAMETERS]
    assert not unknown, f"grounder.yaml has {unknown}, which node.PARAMETERS does not declare: remove them " \
                        "(or, if a comment of the form '# name: ...' was meant, reword it)."
    for name, spec in PARAMETERS.items():
        value, commented, comments = entries[name]
        kind = "(read-only)" if spec.read_only else "(run-time)"
        assert comments and comments[0].startswith(kind), \
            FIX + f"{name}: its comment must start with {kind}, got {comments[:1]}."
        if isinstance(spec.default, Parameter.Type):
            assert commented, FIX + f"{name} has no default: comment it out."
            assert TYPE_CHECKS[spec.default](value), f"{name}: the commented example {value!r} is not a {spec.default}"
        else:
            assert not commented, FIX + f"{name} has the default {spec.default!r}: it must not be commented out."
            # rcl types a value by how it is written (0 is an integer, 0.0 a double), and the node's declaration
            # refuses another type: the file's value must have the default's type, not only an equal value
            assert type(value) is type(spec.default) and value == spec.default, \
                FIX + f"{name}: the file says {value!r} ({type(value).__name__}), the default is " \
                      f"{spec.default!r} ({type(spec.default).__name__})."


def declared_values(params_file, *extra_args):
    """The parameter values a node named grounder gets from rcl for ``--params-file params_file``, declared as
    GrounderNode declares them (from node.PARAMETERS)."""
    context = rclpy.Context()
    rclpy.init(args=["grounder", "--ros-args", "--params-file", str(params_file), *extra_args], context=context)
    try:
        node = rclpy.create_node("grounder", context=context)
        try:
            values = {}
            for name, spec in PARAMETERS.items():
                node.declare_parameter(name, spec.default)
                try:
                    values[name] = node.get_parameter(name).value
                except ParameterUninitializedException:  # typed, no default, not in the file
                    values[name] = None
            return values
        finally:
            node.destroy_node()
    finally:
        rclpy.shutdown(context=context)


def test_rcl_parses_the_params_file_into_the_defaults(tmp_path):
    values = declared_values(config_files.PARAMS_FILE)
    for name, spec in PARAMETERS.items():
        expected = None if isinstance(spec.default, Parameter.Type) else spec.default
        got = list(values[name]) if isinstance(values[name], (list, tuple)) or hasattr(values[name], "tolist") \
            else values[name]
        assert got == expected, (name, got, expected)

    # every commented-out parameter, uncommented, parses too and passes the node's checks
    from lidar_grounding_ros.core import GrounderParams

    text = config_files.PARAMS_FILE.read_text()
    uncommented = re.sub(r"^    # ([a-z][a-z0-9_]*: \S)", r"    \1", text, flags=re.M)
    changed = tmp_path / "grounder.yaml"
    changed.write_text(uncommented)
    values = declared_values(changed)
    for name, (example, commented, _) in read_params_file().items():
        if commented:
            assert list(values[name]) == example, name
    GrounderParams(lidar_to_camera=list(values["lidar_to_camera"]))  # a rigid 4x4


def rviz_displays():
    config = yaml.safe_load(config_files.RVIZ_CONFIG.read_text())
    manager = config["Visualization Manager"]
    return manager, {d["Class"].split("/")[-1]: d for d in manager["Displays"]}


def rviz_qos(profile):
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    return {"Reliability Policy": {ReliabilityPolicy.RELIABLE: "Reliable",
                                   ReliabilityPolicy.BEST_EFFORT: "Best Effort"}[profile.reliability],
            "Durability Policy": {DurabilityPolicy.VOLATILE: "Volatile",
                                  DurabilityPolicy.TRANSIENT_LOCAL: "Transient Local"}[profile.durability]}


def test_rviz_config_shows_cloud_box_and_label_in_lidar_top():
    from lidar_grounding_ros.qos import MARKER_QOS, SENSOR_QOS

    manager, displays = rviz_displays()
    assert manager["Global Options"]["Fixed Frame"] == "LIDAR_TOP"  # the frame of the clouds and the markers
    assert {"Grid", "PointCloud2", "MarkerArray", "Marker"} <= set(displays)
    assert all(d["Class"].startswith(("rviz_default_plugins/", "rviz_common/")) for d in manager["Displays"])
    cloud, array, marker = displays["PointCloud2"], displays["MarkerArray"], displays["Marker"]
    assert cloud["Topic"]["Value"] in ("/LIDAR_TOP", "/points") and cloud["Enabled"] is True
    assert cloud["Channel Name"] == "intensity" and cloud["Position Transformer"] == "XYZ"
    # the node's topics in the root namespace; the label (TEXT_VIEW_FACING) only comes in the MarkerArray
    assert array["Topic"]["Value"] == "/grounding/markers" and array["Enabled"] is True
    assert marker["Topic"]["Value"] == "/grounding/marker"
    for display in (array, marker):
        assert display["Namespaces"] == {messages.GROUNDING_NS: True}
    # a subscriber asking for more than the publisher offers gets nothing: the QoS must be qos.py's
    for display, profile in ((cloud, SENSOR_QOS), (array, MARKER_QOS), (marker, MARKER_QOS)):
        for policy, value in rviz_qos(profile).items():
            assert display["Topic"][policy] == value, (display["Name"], policy)
    assert {"Panels", "Visualization Manager", "Window Geometry"} <= set(yaml.safe_load(
        config_files.RVIZ_CONFIG.read_text()))


def test_config_files_paths(capsys):
    assert config_files.PARAMS_FILE.is_file() and config_files.RVIZ_CONFIG.is_file()
    assert config_files.PARAMS_FILE.parent == config_files.FASTDDS_PROFILE.parent
    assert config_files.main(["rviz"]) == 0 and capsys.readouterr().out.strip() == str(config_files.RVIZ_CONFIG)
    assert config_files.main([]) == 0 and capsys.readouterr().out.strip() == str(config_files.PARAMS_FILE)
    assert config_files.main(["nope"]) == 2
