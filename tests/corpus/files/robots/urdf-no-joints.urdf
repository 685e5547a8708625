<?xml version="1.0"?>
<robot name="r"><link name="base_link"/></robot>
