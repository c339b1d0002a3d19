<?xml version="1.0"?>
<?xml-model href="http://download.ros.org/schema/package_format3.xsd" schematypens="http://www.w3.org/2001/XMLSchema"?>
<package format="3">
  <name>dpcr_ros</name>
  <version>0.1.0</version>
  <description>Decision PCR registration verification: sight-view constraint plus a KPConv decision model that picks
    the correct rigid transform among registration hypotheses and says how sure it is.</description>
  <maintainer email="dpcr_ros@example.org">dpcr_ros developers</maintainer>
  <license>Apache-2.0</license>

  <exec_depend>rclpy</exec_depend>
  <exec_depend>sensor_msgs</exec_depend>
  <exec_depend>geometry_msgs</exec_depend>
  <exec_depend>std_msgs</exec_depend>
  <exec_depend>diagnostic_msgs</exec_depend>
  <exec_depend>rosgraph_msgs</exec_depend>
  <exec_depend>ament_index_python</exec_depend>
  <!-- the node and the library (setup.py install_requires) -->
  <exec_depend>python3-numpy</exec_depend>
  <exec_depend>python3-scipy</exec_depend>
  <exec_depend>python3-torch-pip</exec_depend>
  <exec_depend>python3-open3d-pip</exec_depend>
  <!-- Only what the node imports. The offline executables (train, build_dataset, evaluate, calibrate, simulate;
       bag_replay, bag_record, demo) import their own needs where they are used; install them with
       pip install "dpcr_ros[train,bags]" (setup.py extras: pyyaml, tqdm, matplotlib; rosbags) -->

  <test_depend>python3-pytest</test_depend>

  <export>
    <build_type>ament_python</build_type>
  </export>
</package>
