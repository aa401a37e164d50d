<launch>
  <!-- A converted bag (`hero-slam convert`) replayed into the slam executable on the bag's time:
         ros2 launch hero_slam_ros replay.launch.xml bag:=bags/fr1desk rate:=0.5
       The player waits until the slam process subscribes, publishes /clock, and exits at the
       end of the bag; stop the mapping with Ctrl-C to save the map into save_dir. -->
  <arg name="bag" description="the rosbag2 folder to play"/>
  <arg name="rate" default="1.0" description="playback speed factor"/>
  <arg name="color" default="/camera/color/image_raw" description="the bag's colour image topic"/>
  <arg name="depth" default="/camera/depth/image_raw" description="the bag's depth image topic"/>
  <arg name="camera_info" default="/camera/color/camera_info" description="the bag's camera_info topic"/>
  <arg name="device" default="auto" description="torch device: auto, cpu, cuda or cuda:N"/>
  <arg name="save_dir" default="~/.ros/hero_slam" description="folder of the saved map"/>
  <!-- Here too: the included file's launch configurations may be scoped to it. -->
  <let name="sigterm_timeout" value="60"/>
  <include file="$(find-pkg-share hero_slam_ros)/launch/slam.launch.xml">
    <arg name="color" value="$(var color)"/>
    <arg name="depth" value="$(var depth)"/>
    <arg name="camera_info" value="$(var camera_info)"/>
    <arg name="device" value="$(var device)"/>
    <arg name="save_dir" value="$(var save_dir)"/>
    <arg name="use_sim_time" value="true"/>
  </include>
  <node pkg="hero_slam_ros" exec="replay" output="screen">
    <param name="bag" value="$(var bag)"/>
    <param name="rate" value="$(var rate)"/>
    <param name="clock" value="true"/>
    <param name="wait_for_subscribers" value="true"/>
    <param name="delay" value="0.5"/>
    <!-- The camera topics only: the player waits for a subscriber on each topic it plays. -->
    <param name="topics" value="['$(var color)', '$(var depth)', '$(var camera_info)']"/>
  </node>
</launch>
