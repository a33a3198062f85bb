BspeedJ0@ ÕAÙ§ÔAa,ÔAÕÓA…ŞÑA
?ÑAp¼ÏAáÏAœëÍA^¡ÌAXÈÊA¯qÊA