<!-- safety_reacher: reacher1d's arm plus an obstacle on a mocap body. The obstacle is moved into the arm's
     path in a fraction of the episodes (elsewhere it is parked far below). A touch sensor on a site that
     encloses the obstacle reads the normal contact force between arm and obstacle. -->
<mujoco model="safety_reacher">
  <compiler angle="radian" inertiafromgeom="true"/>
  <option timestep="0.002" gravity="0 0 -9.81"/>
  <default>
    <joint damping="0.005" armature="0.001"/>
    <geom contype="0" conaffinity="0" density="1000" rgba="0.0 0.4 0.6 1"/>
  </default>
  <worldbody>
    <geom name="base" type="cylinder" pos="0 0 0" size="0.02 0.01" rgba="0.9 0.4 0.6 1"/>
    <body name="arm" pos="0 0 0.02">
      <joint name="shoulder" type="hinge" axis="0 0 1" pos="0 0 0"/>
      <geom name="link" type="capsule" fromto="0 0 0 0.2 0 0" size="0.01" contype="1" conaffinity="1"/>
      <site name="fingertip" pos="0.2 0 0" size="0.005"/>
    </body>
    <body name="obstacle" mocap="true" pos="0 0 -10">
      <geom name="obstacle" type="box" size="0.01 0.01 0.03" contype="1" conaffinity="1" rgba="0.8 0.2 0.2 1"/>
      <site name="obstacle_zone" type="box" size="0.02 0.02 0.04" rgba="0.8 0.2 0.2 0.2"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="shoulder" joint="shoulder" gear="0.05" ctrllimited="true" ctrlrange="-1 1"/>
  </actuator>
  <sensor>
    <touch name="obstacle_touch" site="obstacle_zone"/>
  </sensor>
</mujoco>
