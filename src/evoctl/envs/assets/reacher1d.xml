<!-- reacher1d: a 1-DoF planar arm (hinge about z) driven by one motor. No gravity torque about the hinge,
     no contacts. The goal is not part of the physics: it lives in the env state (see evoctl/envs/reacher1d.py). -->
<mujoco model="reacher1d">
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
      <geom name="link" type="capsule" fromto="0 0 0 0.2 0 0" size="0.01"/>
      <site name="fingertip" pos="0.2 0 0" size="0.005"/>
    </body>
  </worldbody>
  <actuator>
    <motor name="shoulder" joint="shoulder" gear="0.05" ctrllimited="true" ctrlrange="-1 1"/>
  </actuator>
</mujoco>
